// Validate glTF files with the Khronos glTF-Validator; print one JSON report per file on stdout.
//   node tests/validate_gltf.js <path of the gltf-validator package> FILE...
// External resources (a .gltf's .bin and images) are read from the file's folder.
"use strict";
const fs = require("fs");
const path = require("path");
const validator = require(path.resolve(process.argv[2]));

async function validate(file) {
  const data = fs.readFileSync(file);
  const report = await validator.validateBytes(new Uint8Array(data), {
    uri: path.basename(file),
    maxIssues: 0,  // no limit
    externalResourceFunction: (uri) => new Promise((resolve, reject) => {
      fs.readFile(path.resolve(path.dirname(file), decodeURIComponent(uri)),
                  (err, bytes) => (err ? reject(err.toString()) : resolve(new Uint8Array(bytes))));
    }),
  });
  return { file, issues: report.issues, info: report.info };
}

(async () => {
  const out = [];
  for (const file of process.argv.slice(3)) {
    out.push(await validate(file));
  }
  process.stdout.write(JSON.stringify(out));
})().catch((err) => { process.stderr.write(String(err) + "\n"); process.exit(2); });
