#!/usr/bin/env bash
# Install the external clients the `clients` test suite (tests/clients, `pytest -m clients`) runs:
#   * Blender (Debian package `blender`): imports the BVH and GLB exports headless;
#   * Chromium (Debian package `chromium`): renders `bundlebody view` / `bundlebody report` pages;
#   * gltf-validator (Khronos, npm) and playwright-core (npm, drives the system Chromium), into the
#     project-local, git-ignored folder .clients/ (override with BUNDLEBODY_CLIENTS_DIR).
# Idempotent: what is already there (at the pinned npm versions) is left alone. Prints what it did.
# Needs root (or sudo) for apt-get, and node/npm on PATH for the npm part. Exits non-zero if any
# client is still missing at the end; the tests themselves skip (with the reason) whatever is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

GLTF_VALIDATOR_VERSION=2.0.0-dev.3.10
PLAYWRIGHT_CORE_VERSION=1.66.0
CLIENTS_DIR="${BUNDLEBODY_CLIENTS_DIR:-.clients}"
start=$(date +%s)
installed=()
missing=()

# ---------------------------------------------------------------------------------------- apt: Blender, Chromium
apt_packages=()
command -v blender >/dev/null 2>&1 || apt_packages+=(blender)
command -v chromium >/dev/null 2>&1 || apt_packages+=(chromium)
# Debian's Blender runs on the system Python; its glTF importer needs numpy, which the package does not declare.
[ -d /usr/lib/python3/dist-packages/numpy ] || apt_packages+=(python3-numpy)
# Chromium renders page text; without any font it draws boxes.
if ! ls /usr/share/fonts/truetype/dejavu/DejaVuSans.ttf >/dev/null 2>&1; then apt_packages+=(fonts-dejavu-core); fi
if ((${#apt_packages[@]})); then
  SUDO=""
  if [ "$(id -u)" -ne 0 ]; then
    if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else SUDO="none"; fi
  fi
  if [ "$SUDO" = "none" ] || ! command -v apt-get >/dev/null 2>&1; then
    echo "install_clients: cannot apt-get install ${apt_packages[*]} (not root, no sudo, or no apt-get)" >&2
  else
    echo "install_clients: apt-get install ${apt_packages[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${apt_packages[@]}" >/dev/null
    installed+=("${apt_packages[@]}")
  fi
fi

# ---------------------------------------------------------------------------------------- npm: gltf-validator, playwright-core
npm_version() {  # the installed version of an npm package in $CLIENTS_DIR, or nothing
  local f="$CLIENTS_DIR/node_modules/$1/package.json"
  [ -f "$f" ] && node -e "process.stdout.write(require(process.argv[1]).version)" "$PWD/$f" 2>/dev/null || true
}
if command -v npm >/dev/null 2>&1 && command -v node >/dev/null 2>&1; then
  mkdir -p "$CLIENTS_DIR"
  [ -f "$CLIENTS_DIR/.gitignore" ] || printf '# installed by .ci/install_clients.sh; never committed\n*\n' > "$CLIENTS_DIR/.gitignore"
  wanted=()
  [ "$(npm_version gltf-validator)" = "$GLTF_VALIDATOR_VERSION" ] || wanted+=("gltf-validator@$GLTF_VALIDATOR_VERSION")
  [ "$(npm_version playwright-core)" = "$PLAYWRIGHT_CORE_VERSION" ] || wanted+=("playwright-core@$PLAYWRIGHT_CORE_VERSION")
  if ((${#wanted[@]})); then
    echo "install_clients: npm install ${wanted[*]} into $CLIENTS_DIR"
    PLAYWRIGHT_SKIP_BROWSER_DOWNLOAD=1 npm install --prefix "$CLIENTS_DIR" --no-audit --no-fund --loglevel=error "${wanted[@]}" >/dev/null
    installed+=("${wanted[@]}")
  fi
else
  echo "install_clients: node/npm not found: gltf-validator and playwright-core not installed" >&2
fi

# ---------------------------------------------------------------------------------------- summary
echo "install_clients: installed now: ${installed[*]:-nothing (all present)} ($(( $(date +%s) - start )) s)"
if command -v blender >/dev/null 2>&1; then
  echo "  blender:         $(blender --version 2>/dev/null | head -n1)"
else missing+=(blender); fi
[ -d /usr/lib/python3/dist-packages/numpy ] || missing+=(python3-numpy)
if command -v chromium >/dev/null 2>&1; then
  echo "  chromium:        $(chromium --version 2>/dev/null | head -n1)"
else missing+=(chromium); fi
v=$(npm_version gltf-validator); if [ -n "$v" ]; then echo "  gltf-validator:  $v ($CLIENTS_DIR)"; else missing+=(gltf-validator); fi
v=$(npm_version playwright-core); if [ -n "$v" ]; then echo "  playwright-core: $v ($CLIENTS_DIR)"; else missing+=(playwright-core); fi
if ((${#missing[@]})); then
  echo "install_clients: MISSING ${missing[*]}" >&2
  exit 1
fi
