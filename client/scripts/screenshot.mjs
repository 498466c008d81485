// Screenshots of the built pages with Debian's headless Chromium (playwright-core; no browser download).
// Usage: node scripts/screenshot.mjs [outDir]   (run `npm run build` first)
// Also a smoke test: fails on page errors / console errors, and checks the mouth region changes with FAPs.
import { createServer } from 'node:http';
import { readFile, mkdir } from 'node:fs/promises';
import { existsSync } from 'node:fs';
import { extname, join, normalize, dirname } from 'node:path';
import { fileURLToPath } from 'node:url';
import { chromium } from 'playwright-core';

const here = dirname(fileURLToPath(import.meta.url));
const dist = join(here, '..', 'dist');
const outDir = process.argv[2] ?? join(here, '..', 'screenshots');
const CHROMIUM = process.env.CHROMIUM_PATH ?? '/usr/bin/chromium';
if (!existsSync(join(dist, 'index.html'))) { console.error('screenshot: run `npm run build` first'); process.exit(1); }
if (!existsSync(CHROMIUM)) { console.error(`screenshot: ${CHROMIUM} not found (apt-get install chromium)`); process.exit(1); }

const types = { '.html': 'text/html', '.js': 'text/javascript', '.css': 'text/css', '.json': 'application/json', '.wasm': 'application/wasm' };
const server = createServer(async (req, res) => {
  const path = normalize(decodeURIComponent(new URL(req.url, 'http://x').pathname)).replace(/^(\.\.[/\\])+/, '');
  try {
    const body = await readFile(join(dist, path === '/' ? 'index.html' : path));
    res.writeHead(200, { 'content-type': types[extname(path)] ?? 'application/octet-stream' });
    res.end(body);
  } catch { res.writeHead(404); res.end('not found'); }
});
await new Promise((r) => server.listen(0, '127.0.0.1', r));
const base = `http://127.0.0.1:${server.address().port}`;

const browser = await chromium.launch({
  executablePath: CHROMIUM,
  args: ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
    '--disable-sync', '--no-first-run', '--autoplay-policy=no-user-gesture-required', '--use-angle=swiftshader', '--enable-unsafe-swiftshader'],
});
const errors = [];
async function shot(query, file, clip) {
  const page = await browser.newPage({ viewport: { width: 1100, height: 760 } });
  page.on('pageerror', (e) => errors.push(`${query}: ${e.message}`));
  page.on('console', (m) => { if (m.type() === 'error') errors.push(`${query}: ${m.text()}`); });
  await page.goto(`${base}/index.html${query}`);
  try {
    await page.waitForFunction(() => window.__mouthpiece?.ready === true, null, { timeout: 30000 });
  } catch (e) {
    console.error(`page ${query} never became ready; errors so far:\n${errors.join('\n')}`);
    throw e;
  }
  await page.waitForTimeout(600);
  const buf = await page.screenshot({ path: join(outDir, file), clip });
  await page.close();
  return buf;
}
await mkdir(outDir, { recursive: true });
const faceClip = { x: 0, y: 0, width: 780, height: 760 };
const neutral = await shot('?', 'neutral.png', faceClip);
const open = await shot('?faps=51:60,52:-520,59:-40,60:-40,3:0', 'open-mouth.png', faceClip);
await shot('?', 'page.png');
if (process.env.SIDE) await shot('?yaw=1.2', 'side.png', faceClip);
await browser.close();
server.close();
const differ = Buffer.compare(neutral, open) !== 0;
console.log(`screenshot: wrote ${outDir}/neutral.png, open-mouth.png, page.png; open != neutral: ${differ}`);
if (errors.length) { console.error('page errors:\n' + errors.join('\n')); process.exit(1); }
if (!differ) { console.error('open-mouth screenshot equals neutral'); process.exit(1); }
