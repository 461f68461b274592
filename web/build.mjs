// Builds the static operator page: copies src/ and uPlot's distribution files into dist/.
// No bundler on purpose: the page is plain ES modules the browser loads as they are.
import { cpSync, existsSync, mkdirSync, rmSync, writeFileSync } from "node:fs";
import { dirname, join } from "node:path";
import { fileURLToPath } from "node:url";

const here = dirname(fileURLToPath(import.meta.url));
const src = join(here, "src");
const dist = join(here, "dist");
const uplotDist = join(here, "node_modules", "uplot", "dist");
const vendorFiles = ["uPlot.iife.min.js", "uPlot.min.css"];

for (const name of vendorFiles) {
  if (!existsSync(join(uplotDist, name))) {
    console.error(`build: ${join(uplotDist, name)} is missing; run \`npm ci\` first`);
    process.exit(1);
  }
}

rmSync(dist, { recursive: true, force: true });
mkdirSync(join(dist, "vendor"), { recursive: true });
cpSync(src, dist, { recursive: true });
for (const name of vendorFiles) {
  cpSync(join(uplotDist, name), join(dist, "vendor", name));
}
// uPlot is MIT licensed; ship its licence beside the copied files.
cpSync(join(here, "node_modules", "uplot", "LICENSE"), join(dist, "vendor", "uPlot.LICENSE"));
writeFileSync(join(dist, ".built"), new Date().toISOString() + "\n");
console.log(`build: wrote ${dist}`);
