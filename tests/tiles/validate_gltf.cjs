// The Khronos glTF-Validator over GLB files: prints one JSON line per file (errors, warnings, the count of each issue
// code of any severity, the first messages).
// Usage: NODE_PATH=<node_modules> node validate_gltf.cjs FILE.glb ...
const fs = require("fs");
const validator = require("gltf-validator");

(async () => {
  for (const path of process.argv.slice(2)) {
    const report = await validator.validateBytes(new Uint8Array(fs.readFileSync(path)), {
      maxIssues: 50, externalResourceFunction: () => Promise.reject(new Error("no external resources")),
    });
    const issues = report.issues;
    const codes = {};
    for (const m of issues.messages) codes[m.code] = (codes[m.code] || 0) + 1;
    console.log(JSON.stringify({
      path, errors: issues.numErrors, warnings: issues.numWarnings, codes,
      messages: issues.messages.filter((m) => m.severity <= 1).slice(0, 8).map((m) => `${m.code} ${m.pointer || ""}: ${m.message}`),
    }));
  }
})().catch((e) => { console.error(e); process.exit(1); });
