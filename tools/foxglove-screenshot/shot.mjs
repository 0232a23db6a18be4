// Opens a recording in a Lichtblick web build (the open-source Foxglove Studio) in headless
// Chromium and saves a screenshot of the window.
//
//   node shot.mjs SITE RECORDING OUT.png [--layout FILE] [--at FRACTION] [--wait-ms N]
//
// RECORDING is a run.mcap, or the ws:// address of a live view (`auvnet launch --live`).
// SITE is a built Lichtblick web app (`web/.webpack` of a Lichtblick checkout, see
// build-lichtblick.sh). The recording and the layout are served beside it; the layout is
// set as the app's default layout the way Lichtblick's own container does (its index.html
// placeholder). `--at` moves the playback bar to that fraction of the recording before the
// screenshot.
import chromium from "@sparticuz/chromium";
import puppeteer from "puppeteer-core";
import handler from "serve-handler";
import fs from "node:fs";
import http from "node:http";
import path from "node:path";

const WIDTH = 1600;
const HEIGHT = 1000;
// The playback bar's slider spans the window just above the playback controls.
const SLIDER_Y = 942;
const SLIDER_MARGIN = 8;

function parse(argv) {
  const positional = [];
  const options = { layout: null, at: null, waitMs: 25000 };
  for (let i = 0; i < argv.length; i++) {
    const arg = argv[i];
    const value = () => {
      if (i + 1 >= argv.length) throw new Error(`${arg} needs a value`);
      return argv[++i];
    };
    if (arg === "--layout") options.layout = value();
    else if (arg === "--at") options.at = Number(value());
    else if (arg === "--wait-ms") options.waitMs = Number(value());
    else positional.push(arg);
  }
  if (positional.length !== 3) {
    throw new Error("usage: node shot.mjs SITE RECORDING OUT.png [--layout FILE] [--at FRACTION] [--wait-ms N]");
  }
  if (options.at !== null && !(options.at >= 0 && options.at <= 1)) {
    throw new Error(`--at must be a fraction in [0, 1], not ${options.at}`);
  }
  const [site, recording, out] = positional;
  return { site, recording, out, ...options };
}

const args = parse(process.argv.slice(2));
const index = fs.readFileSync(path.join(args.site, "index.html"), "utf8");
const placeholder = "/*LICHTBLICK_SUITE_DEFAULT_LAYOUT_PLACEHOLDER*/";
if (args.layout !== null && !index.includes(placeholder)) {
  throw new Error(`${args.site}/index.html has no default-layout placeholder`);
}
const page_html =
  args.layout === null ? index : index.replace(placeholder, fs.readFileSync(args.layout, "utf8"));

const server = http.createServer((req, res) => {
  const url = new URL(req.url, "http://localhost");
  if (url.pathname === "/" || url.pathname === "/index.html") {
    res.setHeader("content-type", "text/html");
    res.end(page_html);
  } else if (url.pathname === "/recording.mcap") {
    // serve-handler answers range requests, which Lichtblick's remote-file source needs.
    handler(req, res, { public: path.dirname(path.resolve(args.recording)), rewrites: [{ source: "/recording.mcap", destination: `/${path.basename(args.recording)}` }] });
  } else {
    handler(req, res, { public: args.site });
  }
});
await new Promise((resolve) => server.listen(0, "127.0.0.1", resolve));
const base = `http://127.0.0.1:${server.address().port}`;
// A ws:// address is a live view (`auvnet launch --live`), anything else a recording file.
const live = /^wss?:\/\//.test(args.recording);
const url = live
  ? `${base}/?ds=foxglove-websocket&ds.url=${encodeURIComponent(args.recording)}`
  : `${base}/?ds=remote-file&ds.url=${encodeURIComponent(`${base}/recording.mcap`)}`;

const browser = await puppeteer.launch({
  executablePath: await chromium.executablePath(),
  args: [...chromium.args, `--window-size=${WIDTH},${HEIGHT}`],
  headless: true,
  defaultViewport: { width: WIDTH, height: HEIGHT },
});
try {
  const page = await browser.newPage();
  page.on("console", (m) => {
    if (m.type() === "error") console.error("app:", m.text().slice(0, 300));
  });
  // A live connection never goes idle: wait for the page only.
  await page.goto(url, { waitUntil: live ? "load" : "networkidle2", timeout: 120000 });
  await new Promise((resolve) => setTimeout(resolve, args.waitMs));
  if (args.at !== null) {
    const x = SLIDER_MARGIN + args.at * (WIDTH - 2 * SLIDER_MARGIN);
    await page.mouse.click(Math.round(x), SLIDER_Y);
    await new Promise((resolve) => setTimeout(resolve, 8000));
  }
  // Away from the slider (its hover tooltip), and the empty left sidebar closed ("[").
  await page.mouse.move(WIDTH / 2, 20);
  await page.keyboard.press("[");
  await new Promise((resolve) => setTimeout(resolve, 2000));
  await page.screenshot({ path: args.out });
  console.log(`${args.out}: ${args.recording} in ${url}`);
} finally {
  await browser.close();
  server.close();
}
