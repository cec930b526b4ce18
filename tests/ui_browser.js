// The playground in a real headless Chromium (run by .ci/run; needs NODE_PATH with puppeteer-core):
// starts `fc4dfs serve` on the shipped bundle with an API key, loads `/`, gives the page the key,
// generates `surprise` (30 frames), checks the canvas is not blank and the frame counter
// advances, downloads the GLB and the Live Link CSV, plays the ARKit rig, sends an OBJ with the
// wrong vertex count and checks the API's error text on the page, saves screenshots, and prints
// the time from the click to the first frame on screen and the page's weight.
//
//   node tests/ui_browser.js [--binary target/debug/fc4dfs] [--model models/default]
//                            [--chromium /usr/bin/chromium] [--out target/ui-screenshots]
'use strict';

const { spawn } = require('child_process');
const fs = require('fs');
const net = require('net');
const os = require('os');
const path = require('path');
const puppeteer = require('puppeteer-core');

const args = parseArgs(process.argv.slice(2), {
  binary: 'target/debug/fc4dfs',
  model: 'models/default',
  chromium: '/usr/bin/chromium',
  out: 'target/ui-screenshots',
});
// A canvas whose grey levels vary less than this (variance, 0-255 scale) is taken as blank.
const MIN_VARIANCE = 30;
const FRAMES = 30;
const LABEL = 'surprise';
const API_KEY = 'ui-test-key-5f2c';

function parseArgs(argv, defaults) {
  const out = { ...defaults };
  for (let i = 0; i < argv.length; i += 2) {
    const key = argv[i].replace(/^--/, '');
    if (!(key in out) || argv[i + 1] === undefined) throw new Error(`unknown or empty option ${argv[i]}`);
    out[key] = argv[i + 1];
  }
  return out;
}

function check(ok, what) {
  if (!ok) throw new Error(`check failed: ${what}`);
  console.log(`ok: ${what}`);
}

function freePort() {
  return new Promise((resolve, reject) => {
    const server = net.createServer();
    server.once('error', reject);
    server.listen(0, '127.0.0.1', () => {
      const { port } = server.address();
      server.close(() => resolve(port));
    });
  });
}

async function startServer(port, keyFile) {
  const log = fs.openSync(path.join(args.out, 'server.log'), 'w');
  const serve = ['serve', '--model', args.model, '--addr', `127.0.0.1:${port}`, '--workers', '2', '--api-key-file', keyFile];
  const child = spawn(args.binary, serve, {
    stdio: ['ignore', log, log],
  });
  const exited = new Promise((resolve) => {
    child.once('exit', (code) => resolve(code));
    child.once('error', (e) => resolve(e.message));
  });
  const deadline = Date.now() + 120_000;
  while (Date.now() < deadline) {
    const code = await Promise.race([exited, new Promise((r) => setTimeout(() => r(undefined), 250))]);
    if (code !== undefined) throw new Error(`fc4dfs serve exited with ${code}; see ${args.out}/server.log`);
    try {
      const response = await fetch(`http://127.0.0.1:${port}/ready`);
      if (response.ok) return child;
    } catch { /* not listening yet */ }
  }
  child.kill('SIGTERM');
  throw new Error('the server was not ready within 120 s');
}

// Variance of the grey levels of a PNG screenshot's pixels, computed in the page.
async function canvasVariance(page, png) {
  return page.evaluate(async (b64) => {
    const bitmap = await createImageBitmap(await (await fetch(`data:image/png;base64,${b64}`)).blob());
    const c = new OffscreenCanvas(bitmap.width, bitmap.height);
    const g = c.getContext('2d');
    g.drawImage(bitmap, 0, 0);
    const { data } = g.getImageData(0, 0, bitmap.width, bitmap.height);
    let sum = 0; let sum2 = 0; const n = data.length / 4;
    for (let i = 0; i < data.length; i += 4) {
      const y = 0.299 * data[i] + 0.587 * data[i + 1] + 0.114 * data[i + 2];
      sum += y; sum2 += y * y;
    }
    const mean = sum / n;
    return sum2 / n - mean * mean;
  }, Buffer.from(png).toString('base64'));
}

async function frameNumber(page) {
  return page.$eval('#frame-counter', (e) => Number(e.dataset.frame ?? -1));
}

async function main() {
  fs.mkdirSync(args.out, { recursive: true });
  const port = await freePort();
  const profile = fs.mkdtempSync(path.join(os.tmpdir(), 'fc4dfs-chromium-'));
  const keyFile = path.join(profile, 'api-key');
  fs.writeFileSync(keyFile, `${API_KEY}\n`);
  const server = await startServer(port, keyFile);
  const browser = await puppeteer.launch({
    executablePath: args.chromium,
    userDataDir: profile,
    headless: true,
    args: [
      '--headless', '--no-sandbox', '--disable-gpu', '--disable-quic', '--no-first-run',
      '--disable-background-networking', '--disable-component-update', '--disable-sync',
      // WebGL without a GPU: ANGLE on SwiftShader
      '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
    ],
  });
  try {
    await run(browser, `http://127.0.0.1:${port}/`, path.join(profile, 'downloads'));
  } finally {
    await browser.close();
    server.kill('SIGTERM');
    fs.rmSync(profile, { recursive: true, force: true });
  }
}

async function waitForFile(file, timeoutMs = 30_000) {
  const deadline = Date.now() + timeoutMs;
  while (Date.now() < deadline) {
    if (fs.existsSync(file) && fs.statSync(file).size > 0) {
      await new Promise((r) => setTimeout(r, 200));
      return fs.readFileSync(file);
    }
    await new Promise((r) => setTimeout(r, 100));
  }
  throw new Error(`no download ${file} within ${timeoutMs} ms`);
}

async function run(browser, url, downloads) {
  const page = await browser.newPage();
  fs.mkdirSync(downloads, { recursive: true });
  const cdp = await page.createCDPSession();
  await cdp.send('Browser.setDownloadBehavior', { behavior: 'allow', downloadPath: downloads });
  await page.setViewport({ width: 1280, height: 800 });
  const problems = [];
  page.on('pageerror', (e) => problems.push(`page error: ${e.message}`));
  page.on('console', (m) => { if (m.type() === 'error' && !/status of (401|422)/.test(m.text())) problems.push(`console: ${m.text()}`); });
  const weights = new Map();
  page.on('response', async (r) => {
    if (!r.url().startsWith(url) || r.url().includes('/v1/')) return;
    try { weights.set(r.url(), (await r.buffer()).length); } catch { /* redirect or no body */ }
  });

  await page.goto(url, { waitUntil: 'networkidle0' });
  const renderer = await page.evaluate(() => {
    const g = document.createElement('canvas').getContext('webgl2');
    const e = g && g.getExtension('WEBGL_debug_renderer_info');
    return g ? g.getParameter(e ? e.UNMASKED_RENDERER_WEBGL : g.RENDERER) : 'no WebGL2';
  });
  console.log(`WebGL: ${renderer}`);
  // the server has a key: the page asks for it, then reads the model with it
  await page.waitForFunction(() => document.getElementById('message').textContent.includes('API key'), { timeout: 30_000 });
  check(await page.$eval('#generate', (e) => e.disabled), 'without the key the page asks for it and cannot generate');
  await page.type('#api-key', API_KEY);
  await page.click('#connect');
  await page.waitForFunction(() => !document.getElementById('generate').disabled, { timeout: 30_000 });
  const pageBytes = [...weights.values()].reduce((a, b) => a + b, 0);
  const vendored = [...weights].filter(([u]) => u.includes('/ui/vendor/')).reduce((a, [, b]) => a + b, 0);
  console.log(`page weight: ${(pageBytes / 1024).toFixed(1)} KB in ${weights.size} files `
    + `(vendored three.js ${(vendored / 1024).toFixed(1)} KB, ours ${((pageBytes - vendored) / 1024).toFixed(1)} KB)`);

  await page.select('#label', LABEL);
  await page.select('#length-kind', 'frames');
  await page.$eval('#frames', (e, n) => { e.value = String(n); }, FRAMES);
  const clicked = Date.now();
  await page.click('#generate');
  await page.waitForFunction(() => document.body.dataset.state === 'playing' || document.body.dataset.state === 'error', { timeout: 120_000 });
  const firstFrameMs = Date.now() - clicked;
  const state = await page.evaluate(() => document.body.dataset.state);
  check(state === 'playing', `generate ${LABEL} plays (page says: ${await page.$eval('#message', (e) => e.textContent)})`);
  const pageFirstFrame = await page.evaluate(() => document.body.dataset.firstFrameMs);
  const timing = await page.$$eval('.timing dd', (d) => d.map((x) => x.textContent));
  console.log(`click -> first frame on screen: ${firstFrameMs} ms (measured by this script); page's own figure ${pageFirstFrame} ms; `
    + `first byte ${timing[0]}, whole answer ${timing[1]}, GLB ${timing[3]}`);

  const curl = await page.$eval('#curl', (e) => e.textContent);
  check(curl.includes('Authorization: Bearer $FC4DFS_API_KEY') && !curl.includes(API_KEY) && curl.includes('"label":"surprise"'),
    'the curl command names the key as $FC4DFS_API_KEY, never the key itself');
  const frames = await page.$eval('#scrub', (e) => Number(e.max) + 1);
  check(frames === FRAMES, `the scrub slider spans ${FRAMES} frames (${frames})`);
  // Uneven pauses: on a loaded machine each read waits about 0.25 s for the software-rendered
  // page, and even 0.25 s pauses made the reads land every half of the 1 s loop, on two
  // frames only (23 -> 9 -> 23 -> 9 ...) while it played.
  const seen = [await frameNumber(page)];
  for (const pause of [120, 310, 190, 410, 260, 150, 340]) {
    await new Promise((r) => setTimeout(r, pause));
    seen.push(await frameNumber(page));
  }
  check(new Set(seen).size >= 3 && seen.every((f) => f >= 0 && f < FRAMES),
    `the frame counter advances while playing (${seen.join(' -> ')})`);
  const drawn = await page.evaluate(() => new Promise((resolve) => {
    let n = 0; const t0 = performance.now();
    const step = () => { n++; if (performance.now() - t0 < 1000) requestAnimationFrame(step); else resolve(n); };
    requestAnimationFrame(step);
  }));
  console.log(`rendering: ${drawn} frames drawn in 1 s (SwiftShader, software WebGL)`);

  // pause on the apex so the screenshots show the expression
  await page.click('#play');
  await page.$eval('#scrub', (e, k) => { e.value = String(k); e.dispatchEvent(new Event('input')); }, Math.floor(FRAMES / 2));
  await new Promise((r) => setTimeout(r, 300));
  const canvas = await page.$('#view');
  const shot = await canvas.screenshot();
  const variance = await canvasVariance(page, shot);
  check(variance > MIN_VARIANCE, `the canvas is not blank (grey-level variance ${variance.toFixed(0)} > ${MIN_VARIANCE})`);
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: path.join(args.out, 'ui-1280x800.png') });

  await page.select('#colour', 'displacement');
  await new Promise((r) => setTimeout(r, 300));
  const legend = await page.$eval('#legend-max', (e) => e.textContent);
  check(/^\d+(\.\d)? mm$/.test(legend) && parseFloat(legend) > 0, `the displacement legend has a top value (${legend})`);
  await page.screenshot({ path: path.join(args.out, 'ui-1280x800-displacement.png') });
  await page.select('#colour', 'shaded');

  await page.click('#download-glb');
  const glb = await waitForFile(path.join(downloads, `${LABEL}.glb`));
  check(glb.subarray(0, 4).toString() === 'glTF' && glb.readUInt32LE(8) === glb.length, `the GLB download is a whole GLB (${glb.length} bytes)`);
  await page.click('#download-csv');
  const csv = (await waitForFile(path.join(downloads, `${LABEL}.csv`))).toString();
  const rows = csv.trim().split('\n');
  check(rows[0].startsWith('Timecode,BlendShapeCount,') && rows.length === FRAMES + 1,
    `the Live Link CSV download has a header and ${FRAMES} rows (${rows.length - 1})`);

  await page.setViewport({ width: 800, height: 1000 });
  await new Promise((r) => setTimeout(r, 400));
  const overflow = await page.evaluate(() => document.documentElement.scrollWidth - window.innerWidth);
  check(overflow <= 0, `no horizontal scrolling at 800 px wide (overflow ${overflow} px)`);
  await page.screenshot({ path: path.join(args.out, 'ui-800-wide.png'), fullPage: true });
  await page.setViewport({ width: 1280, height: 800 });

  // the ARKit rig: 52 blendshapes whose weights the animation drives
  await page.select('#rig', 'arkit');
  await page.click('#generate');
  await page.waitForFunction(() => document.body.dataset.state !== 'generating', { timeout: 120_000 });
  await page.waitForFunction(() => document.body.dataset.state === 'playing' || document.body.dataset.state === 'error', { timeout: 120_000 });
  const targets = await page.evaluate(() => window.fc4dfsViewer.mesh.morphTargetInfluences.length);
  check(await page.evaluate(() => document.body.dataset.state) === 'playing' && targets === 52,
    `the arkit rig GLB plays with ${targets} morph targets`);
  await page.select('#rig', 'vertex');

  // an OBJ with the wrong vertex count, sent as a template-topology neutral: the API's 422
  const obj = path.join(args.out, 'tetrahedron.obj');
  fs.writeFileSync(obj, 'v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n');
  const input = await page.$('#neutral-file');
  await input.uploadFile(obj);
  await page.waitForFunction(() => document.getElementById('neutral-info').textContent.includes('tetrahedron.obj'));
  await page.select('#neutral-mode', 'obj');
  await page.click('#generate');
  await page.waitForFunction(() => document.body.dataset.state === 'error', { timeout: 60_000 });
  const message = await page.$eval('#message', (e) => e.textContent);
  const live = await page.$eval('#message', (e) => e.getAttribute('aria-live'));
  console.log(`error shown: ${message}`);
  check(live === 'polite' && message.includes('the neutral has 4 vertices') && message.includes('field: neutral'),
    'the page shows the API\'s error message for a 4-vertex neutral, naming the field, in a live region');
  await page.evaluate(() => window.scrollTo(0, 0));
  await page.screenshot({ path: path.join(args.out, 'ui-error.png') });

  // the controls: a 60/40 mix with a timing and a seed goes into the request and its curl
  await page.click('#neutral-clear');
  await page.select('#mix-label', 'happy');
  await page.$eval('#mix-weight', (e) => { e.value = '0.4'; e.dispatchEvent(new Event('input')); });
  for (const [id, v] of [['#ctl-onset', '0.3'], ['#ctl-apex', '0.4'], ['#ctl-offset', '0.3'], ['#ctl-seed', '7']]) {
    await page.$eval(id, (e, x) => { e.value = x; }, v);
  }
  await page.click('#generate');
  await page.waitForFunction(() => document.body.dataset.state === 'playing' || document.body.dataset.state === 'error', { timeout: 120_000 });
  const mixState = await page.evaluate(() => document.body.dataset.state);
  const mixCurl = await page.$eval('#curl', (e) => e.textContent);
  check(mixState === 'playing' && mixCurl.includes('"label":{"surprise":0.6,"happy":0.4}')
    && mixCurl.includes('"timing":{"onset":0.3,"apex":0.4,"offset":0.3}') && mixCurl.includes('"seed":7'),
    `a surprise/happy mix with a timing and a seed plays and is in the curl command (${await page.$eval('#message', (e) => e.textContent)})`);
  await page.screenshot({ path: path.join(args.out, 'ui-controls.png') });
  await page.select('#mix-label', '');
  await page.click('#ctl-clear');

  // keyboard: Tab reaches the Generate button and the focus ring is visible
  await page.focus('#label');
  let reached = false;
  for (let i = 0; i < 40 && !reached; i++) {
    await page.keyboard.press('Tab');
    reached = await page.evaluate(() => document.activeElement && document.activeElement.id === 'generate');
  }
  const outline = await page.$eval('#generate', (e) => getComputedStyle(e).outlineStyle);
  check(reached && outline !== 'none', `Tab reaches Generate and it shows a focus outline (${outline})`);
  const unlabelled = await page.evaluate(() => [...document.querySelectorAll('input, select')]
    .filter((e) => !(e.labels && e.labels.length) && !e.getAttribute('aria-label')).map((e) => e.id));
  check(unlabelled.length === 0, `every input and select has a label (${unlabelled.join(', ') || 'none missing'})`);

  check(problems.length === 0, `no page errors or console errors (${problems.join('; ') || 'none'})`);
  console.log(`screenshots in ${path.resolve(args.out)}`);
}

main().catch((e) => {
  console.error(`ui_browser: ${e.message}`);
  process.exit(1);
});
