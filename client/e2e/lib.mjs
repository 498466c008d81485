// Shared pieces of the real-browser tests (driven by tests/test_browser_*.py against a real server):
// Debian's Chromium through playwright-core (never a downloaded browser), a fake microphone from a WAV file,
// console-error collection, and an in-page sampler of the mouth region's pixels.
import { existsSync, writeFileSync } from 'node:fs';
import { chromium } from 'playwright-core';

import { pixelLag } from './pixelLag.mjs';

export const CHROMIUM = process.env.CHROMIUM_PATH ?? '/usr/bin/chromium';

export function parseArgs(argv = process.argv.slice(2)) {
  const out = {};
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    if (a.startsWith('--')) { const [k, v] = a.slice(2).split('='); out[k] = v ?? argv[++i]; }
  }
  return out;
}

/** Headless Chromium with a fake microphone playing `wav` (looped by Chromium). */
export async function launch(wav) {
  if (!existsSync(CHROMIUM)) throw new Error(`${CHROMIUM} not found (apt-get install -y chromium)`);
  const args = ['--headless', '--no-sandbox', '--disable-gpu', '--disable-background-networking', '--disable-component-update',
    '--disable-sync', '--no-first-run', '--autoplay-policy=no-user-gesture-required', '--use-fake-ui-for-media-stream',
    '--use-fake-device-for-media-stream', '--use-angle=swiftshader', '--enable-unsafe-swiftshader',
    '--disable-renderer-backgrounding', '--disable-background-timer-throttling', '--disable-backgrounding-occluded-windows'];
  if (wav) args.push(`--use-file-for-fake-audio-capture=${wav}`);
  return chromium.launch({ executablePath: CHROMIUM, args, timeout: 60000 });
}

/** A page whose console errors and uncaught exceptions are collected into `errors`. */
export async function openPage(browser, url, errors, label = '') {
  const context = await browser.newContext({ viewport: { width: 640, height: 440 }, deviceScaleFactor: 1 });
  await context.grantPermissions(['microphone']);
  const page = await context.newPage();
  page.on('pageerror', (e) => errors.push(`${label}pageerror: ${e.message}`));
  page.on('console', (m) => { if (m.type() === 'error') errors.push(`${label}console: ${m.text()}`); });
  await page.goto(url, { waitUntil: 'load', timeout: 60000 });
  return page;
}

/**
 * Runs in the page: every `intervalMs` for `durationMs`, reads the mouth box of `canvasSel` (drawing-buffer
 * pixels; the renderer keeps its buffer) downscaled to 48×32 grey, and records its mean absolute difference to
 * the first sample (`neutral`, taken before anything moves) and to the previous sample, with `probe()`'s
 * fields (audio time depicted, speech level there). Also keeps the face crop with the largest opening.
 */
export function pageSampler({ durationMs, intervalMs, canvasSel, boxExpr, probeExpr, keepBest }) {
  const box = new Function(`return (${boxExpr})`)();
  const probe = new Function(`return (${probeExpr})`)();
  const face = document.querySelector(canvasSel);
  const W = 48, H = 32;
  const small = document.createElement('canvas'); small.width = W; small.height = H;
  const g = small.getContext('2d', { willReadFrequently: true });
  const grab = () => {
    const b = box();
    g.drawImage(face, b.x, b.y, b.width, b.height, 0, 0, W, H);
    const d = g.getImageData(0, 0, W, H).data, out = new Float32Array(W * H);
    for (let i = 0; i < W * H; i++) out[i] = 0.299 * d[4 * i] + 0.587 * d[4 * i + 1] + 0.114 * d[4 * i + 2];
    return out;
  };
  const mad = (a, b) => { let s = 0; for (let i = 0; i < a.length; i++) s += Math.abs(a[i] - b[i]); return s / a.length; };
  const mean = (a) => { let s = 0; for (let i = 0; i < a.length; i++) s += a[i]; return s / a.length; };
  const neutral = grab();
  let prev = neutral, prevState = '', best = -1, bestPng = null, lastShot = 0;
  const samples = [];
  const t0 = performance.now();
  return new Promise((resolve) => {
    const timer = setInterval(() => {
      const now = performance.now();
      const cur = grab();
      const p = probe();
      // darkness: an open mouth shows the dark cavity (needs no neutral reference)
      const s = { ms: Math.round(now - t0), toNeutral: mad(cur, neutral), toPrev: mad(cur, prev), dark: 255 - mean(cur), ...p };
      // silence counts only between two frames that both showed FAP frames (not the first jump from neutral)
      s.silence = Boolean(p.silence) && p.state === 'interpolated' && prevState === 'interpolated';
      samples.push(s);
      prev = cur; prevState = p.state;
      if (keepBest && p.speech && s.toNeutral > best && now - lastShot > 250) {
        best = s.toNeutral; lastShot = now;
        const b = box(), cx = b.x + b.width / 2, cy = b.y + b.height / 2 - 1.1 * b.height;
        const side = Math.min(face.width, face.height, 3.2 * b.width);
        const crop = document.createElement('canvas'); crop.width = 320; crop.height = 320;
        crop.getContext('2d').drawImage(face, cx - side / 2, cy - side / 2, side, side, 0, 0, 320, 320);
        bestPng = crop.toDataURL('image/png');
      }
      if (now - t0 >= durationMs) { clearInterval(timer); resolve({ samples, bestPng }); }
    }, intervalMs);
  });
}

/** Classify samples into speech / silence and summarise the mouth motion in each. */
export function summarise(samples) {
  const sp = samples.filter((s) => s.speech === true), si = samples.filter((s) => s.silence === true);
  const mean = (a, k) => (a.length ? a.reduce((x, s) => x + s[k], 0) / a.length : NaN);
  const max = (a, k) => (a.length ? Math.max(...a.map((s) => s[k])) : NaN);
  return {
    n: samples.length, speech: sp.length, silence: si.length,
    speechToNeutralMean: mean(sp, 'toNeutral'), speechToNeutralMax: max(sp, 'toNeutral'), speechToPrevMean: mean(sp, 'toPrev'),
    silenceToPrevMean: mean(si, 'toPrev'), silenceToPrevMax: max(si, 'toPrev'), silenceToNeutralMax: max(si, 'toNeutral'),
  };
}

/** Mouth moves in speech, is still in silence. Returns a list of failures (empty = pass). */
export function checkMotion(sum, label, { requireSilence = true } = {}) {
  const fail = [];
  if (sum.speech < 10) fail.push(`${label}: only ${sum.speech} samples depict speech`);
  if (sum.silence < 5) {
    if (requireSilence) fail.push(`${label}: only ${sum.silence} samples depict silence`);
    if (!(sum.speechToNeutralMax > 4)) fail.push(`${label}: mouth region never changed by > 4 grey levels during speech (max ${sum.speechToNeutralMax?.toFixed(2)})`);
    return fail; // the silence comparisons need silence samples
  }
  if (!(sum.speechToNeutralMax > 4)) fail.push(`${label}: mouth region never changed by > 4 grey levels during speech (max ${sum.speechToNeutralMax?.toFixed(2)})`);
  if (!(sum.speechToPrevMean > 3 * Math.max(0.05, sum.silenceToPrevMean))) fail.push(`${label}: frame-to-frame mouth change in speech (${sum.speechToPrevMean?.toFixed(3)}) is not > 3x that in silence (${sum.silenceToPrevMean?.toFixed(3)})`);
  if (!(sum.silenceToPrevMax < 1.0)) fail.push(`${label}: mouth moved during silence (max frame-to-frame change ${sum.silenceToPrevMax?.toFixed(3)} grey levels)`);
  return fail;
}

/** Runs in the page: a 320×320 PNG (data URL) of the avatar's face in `canvasSel`, framed from its mouth box. */
export function pageCrop({ boxExpr, canvasSel }) {
  const b = new Function(`return (${boxExpr})`)()(), face = document.querySelector(canvasSel);
  const cx = b.x + b.width / 2, cy = b.y + b.height / 2 - 1.1 * b.height;
  const side = Math.min(face.width, face.height, 3.2 * b.width);
  const crop = document.createElement('canvas'); crop.width = 320; crop.height = 320;
  crop.getContext('2d').drawImage(face, cx - side / 2, cy - side / 2, side, side, 0, 0, 320, 320);
  return crop.toDataURL('image/png');
}

/** A square clip around the avatar's face (page CSS pixels), from the mouth box of `canvasSel`. */
export async function faceClip(page, boxExpr, canvasSel) {
  return page.evaluate(({ boxExpr, canvasSel }) => {
    const b = new Function(`return (${boxExpr})`)()(), c = document.querySelector(canvasSel), r = c.getBoundingClientRect();
    const k = r.width / c.width, side = Math.min(r.width, r.height, 3.2 * b.width * k);
    const cx = r.left + (b.x + b.width / 2) * k, cy = r.top + (b.y + b.height / 2 - 1.1 * b.height) * k;
    return { x: Math.max(0, cx - side / 2), y: Math.max(0, cy - side / 2), width: side, height: side };
  }, { boxExpr, canvasSel });
}

export async function savePng(dataUrl, path) {
  const { writeFile } = await import('node:fs/promises');
  await writeFile(path, Buffer.from(dataUrl.split(',')[1], 'base64'));
}

/**
 * Runs in the page: record every FAP frame pushed into `jitterExpr`'s buffer as [audio time, FAP values]
 * (a wrapper around push on that instance; the page is not changed). Read back with `window.__fapLog`.
 */
export function recordFrames({ jitterExpr }) {
  const jb = new Function(`return (${jitterExpr})`)()();
  window.__fapLog = [];
  const push = jb.push.bind(jb);
  jb.push = (t, values, offset = 0) => {
    window.__fapLog.push([t, Array.from(values.slice(offset, offset + jb.nFaps))]);
    return push(t, values, offset);
  };
  return true;
}


/**
 * The pixel A/V lag of `label`'s face and its checks (failures: empty = pass): the pixels follow the FAP track
 * (r > 0.9), |lag| <= 20 ms, and, as a check on the estimator, the same frames 60 ms later measure -60 ± 10 ms.
 * With E2E_DUMP=path the raw samples and frames are written there (to re-run the estimator offline).
 */
export function checkPixelLag(samples, fapLog, label) {
  if (process.env.E2E_DUMP) writeFileSync(process.env.E2E_DUMP, JSON.stringify({ samples, fapLog }));
  const lag = pixelLag(samples, fapLog);
  lag.shifted60 = pixelLag(samples, fapLog.map(([t, v]) => [t + 0.06, v])).lagMs;
  const fail = [];
  if (!(Math.abs(lag.shifted60 + 60) <= 10)) fail.push(`pixel lag estimator does not recover a 60 ms shift for ${label} (got ${lag.shifted60})`);
  if (!(lag.r > 0.9)) fail.push(`${label}: pixels do not follow the FAP track (best r ${lag.r?.toFixed(3)})`);
  else if (!(Math.abs(lag.lagMs) <= 20)) fail.push(`pixel A/V lag of ${label} ${lag.lagMs.toFixed(1)} ms exceeds 20 ms`);
  return { lag, fail };
}
