// Writes ../dist/dvc_plots.html, the page template `dvc plots show` fills (.dvc/config:
// plots.html_template). DVC's own template loads vega, vega-lite and vega-embed from a CDN,
// which leaves a blank page offline; this one inlines the versions package-lock.json pins.
// DVC replaces {plot_divs}; with no {scripts} placeholder it adds no CDN tags.
import { mkdirSync, readFileSync, writeFileSync } from "node:fs";

const libraries = ["vega/build/vega.min.js", "vega-lite/build/vega-lite.min.js", "vega-embed/build/vega-embed.min.js"];
const scripts = libraries
  .map((path) => readFileSync(new URL(`node_modules/${path}`, import.meta.url), "utf8"))
  .map((code) => `<script>${code.replaceAll("</script", "<\\/script")}</script>`)
  .join("\n");
const page = `<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>Training curves (dvc plots show)</title>
${scripts}
<style>body { font: 13px sans-serif; } table { border-spacing: 15px; }</style>
</head>
<body>
{plot_divs}
</body></html>
`;
mkdirSync(new URL("../dist/", import.meta.url), { recursive: true });
writeFileSync(new URL("../dist/dvc_plots.html", import.meta.url), page);
