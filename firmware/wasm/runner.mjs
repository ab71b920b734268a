// MicroPython (its WebAssembly port) under Node.js, running the ENC3 firmware's core.
//
//   node runner.mjs script FILE.py   run FILE.py beside the firmware's files; its output on stdout
//   node runner.mjs serve            corehost.handle() on every stdin line, its answer a stdout line
//
// The firmware's hardware-free files (firmware/*.py) are copied into the
// interpreter's root folder, where `import enc3core` finds them as on a board.
import { readFileSync, readdirSync } from "node:fs";
import { dirname, join } from "node:path";
import { createInterface } from "node:readline";
import { fileURLToPath } from "node:url";
import { loadMicroPython } from "@micropython/micropython-webassembly-pyscript";

const here = dirname(fileURLToPath(import.meta.url));
const firmware = dirname(here);
const HARDWARE = new Set(["board.py", "ssi.py", "main.py", "__init__.py"]);

let output = "";
const mp = await loadMicroPython({
  heapsize: 4 * 1024 * 1024,
  linebuffer: false,
  stdout: (data) => { output += typeof data === "string" ? data : new TextDecoder().decode(data); },
  stderr: (data) => { process.stderr.write(data); },
});
for (const name of readdirSync(firmware)) {
  if (name.endsWith(".py") && !HARDWARE.has(name)) {
    mp.FS.writeFile("/" + name, readFileSync(join(firmware, name)));
  }
}

function flush() {
  if (output) { process.stdout.write(output); output = ""; }
}

const [mode, file] = process.argv.slice(2);
if (mode === "script") {
  try {
    mp.runPython(readFileSync(file, "utf8"));
  } catch (err) {
    flush();
    process.stderr.write(String(err && err.message ? err.message : err) + "\n");
    process.exit(1);
  }
  flush();
} else if (mode === "serve") {
  const host = mp.pyimport("corehost");
  const lines = createInterface({ input: process.stdin, crlfDelay: Infinity });
  for await (const line of lines) {
    let answer;
    try {
      answer = host.handle(line);
    } catch (err) {
      answer = "E " + String(err && err.message ? err.message : err).split("\n").join(" | ");
    }
    flush();
    process.stdout.write(answer + "\n");
  }
} else {
  process.stderr.write("usage: node runner.mjs script FILE.py | serve\n");
  process.exit(2);
}
