// Validate a .glb with the Khronos glTF validator (npm package gltf-validator) and print its report as JSON.
// usage: NODE_PATH=.cache/node/node_modules node validate_gltf.cjs FILE.glb
const fs = require('fs');
const validator = require('gltf-validator');
const file = process.argv[2];
validator
  .validateBytes(new Uint8Array(fs.readFileSync(file)), { maxIssues: 200 })
  .then((report) => {
    process.stdout.write(JSON.stringify(report));
  })
  .catch((err) => {
    process.stderr.write(`validator failed: ${err}\n`);
    process.exit(2);
  });
