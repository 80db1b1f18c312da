#!/usr/bin/env bash
# Development-time only: rebuild three.bundle.min.js (the copy of three.js that `bundlebody view` inlines
# into its pages) from the npm registry. Nothing here runs when bundlebody is used: the pages never touch
# the network. Needs node and npm. Usage: bash vendor_three.sh [THREE_VERSION]
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
THREE_VERSION="${1:-0.187.0}"
ESBUILD_VERSION=0.28.2
work="$(mktemp -d)"
trap 'rm -rf "$work"' EXIT
cd "$work"
npm install --no-audit --no-fund --loglevel=error "three@$THREE_VERSION" "esbuild@$ESBUILD_VERSION" >/dev/null
# One classic (non-module) script defining the global THREE: the whole library plus the two add-ons the
# viewer uses. A classic inline script, because a page opened from file:// cannot import ES modules.
cat > entry.js <<'JS'
export * from 'three';
export { OrbitControls } from 'three/examples/jsm/controls/OrbitControls.js';
export { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';
JS
./node_modules/.bin/esbuild entry.js --bundle --minify --format=iife --global-name=THREE \
  --legal-comments=none --target=es2020 --outfile=bundle.js --log-level=warning
version="$(node -e "console.log(require('./node_modules/three/package.json').version)")"
{
  echo "/*! three.js $version (threejs.org, npm package \"three\"), with OrbitControls and GLTFLoader"
  echo " * from three/examples/jsm, bundled into one classic script (global THREE) by esbuild $ESBUILD_VERSION"
  echo " * for bundlebody's viewer (src/bundlebody/viz/viewer_assets/vendor_three.sh). Licence:"
  echo " *"
  sed 's/^/ * /; s/[[:space:]]*$//' node_modules/three/LICENSE
  echo " */"
  cat bundle.js
} > "$here/three.bundle.min.js"
cp node_modules/three/LICENSE "$here/three.LICENSE.txt"
echo "wrote $here/three.bundle.min.js ($(wc -c < "$here/three.bundle.min.js") bytes, three $version)"
sha256sum "$here/three.bundle.min.js"
