// Validate a .glb or .gltf (with its external .bin) with the Khronos glTF-Validator; print the JSON report.
// usage: node validate_gltf.js FILE   (NODE_PATH must contain the folder holding node_modules/gltf-validator)
'use strict';
const fs = require('fs');
const path = require('path');
const validator = require('gltf-validator');

const file = process.argv[2];
const dir = path.dirname(file);
const bytes = new Uint8Array(fs.readFileSync(file));
validator.validateBytes(bytes, {
  uri: path.basename(file),
  maxIssues: 0,  // report everything
  externalResourceFunction: (uri) => new Promise((resolve, reject) => {
    const target = path.resolve(dir, decodeURIComponent(uri));
    fs.readFile(target, (err, data) => (err ? reject(err.toString()) : resolve(new Uint8Array(data))));
  }),
}).then((report) => {
  process.stdout.write(JSON.stringify(report, null, 1) + '\n');
}, (error) => {
  process.stderr.write('gltf-validator failed: ' + error + '\n');
  process.exit(3);
});
