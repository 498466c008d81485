// Shared pieces of the real-browser tests (driven by tests/test_browser_*.py against a real server):
// Debian's Chromium through playwright-core (never a downloaded browser), a fake microphone from a WAV file,
// console-error collection, and an in-page sampler of the mouth region's pixels.
import { existsSync } from 'node:fs';
import { chromium } from 'playwright-core';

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
 * Runs in the page: record every FAP frame pushed into `jitterExpr`'s buffer as [audio time, value of FAP #k]
 * (a wrapper around push on that instance; the page is not changed). Read back with `window.__fapLog`.
 */
export function recordFrames({ jitterExpr, k }) {
  const jb = new Function(`return (${jitterExpr})`)()();
  window.__fapLog = [];
  const push = jb.push.bind(jb);
  jb.push = (t, values, offset = 0) => { window.__fapLog.push([t, values[offset + k]]); return push(t, values, offset); };
  return true;
}

/**
 * A/V lag seen in pixels: the lag L (ms) that best aligns the rendered mouth (`dark`: how dark the mouth region
 * is, i.e. how much cavity shows) with the
 * FAP track at the audio time audible when that frame is shown (`aud`, s) minus L — Pearson r over lags
 * -maxMs..maxMs in 5 ms steps, parabolic refinement at the peak. L > 0: the face shows audio from L ms ago.
 */
export function pixelLag(samples, frames, maxMs = 200) {
  const f = [...frames].sort((a, b) => a[0] - b[0]);
  const at = (t) => {
    if (!f.length || t < f[0][0] || t > f[f.length - 1][0]) return NaN;
    let lo = 0, hi = f.length - 1;
    while (hi - lo > 1) { const mid = (lo + hi) >> 1; if (f[mid][0] <= t) lo = mid; else hi = mid; }
    const [ta, va] = f[lo], [tb, vb] = f[hi];
    return tb > ta ? va + ((t - ta) / (tb - ta)) * (vb - va) : va;
  };
  const use = samples.filter((s) => Number.isFinite(s.aud) && s.state === 'interpolated');
  const corr = (L) => {
    const xs = [], ys = [];
    for (const s of use) { const v = at(s.aud - L / 1000); if (Number.isFinite(v)) { xs.push(s.dark); ys.push(Math.abs(v)); } }
    const n = xs.length;
    if (n < 20) return NaN;
    const mx = xs.reduce((a, b) => a + b) / n, my = ys.reduce((a, b) => a + b) / n;
    let sxy = 0, sxx = 0, syy = 0;
    for (let i = 0; i < n; i++) { sxy += (xs[i] - mx) * (ys[i] - my); sxx += (xs[i] - mx) ** 2; syy += (ys[i] - my) ** 2; }
    return sxy / Math.sqrt(sxx * syy);
  };
  let best = -Infinity, bestL = NaN;
  const rs = [];
  for (let L = -maxMs; L <= maxMs; L += 5) { const r = corr(L); rs.push(r); if (r > best) { best = r; bestL = L; } }
  let lag = bestL;
  const i = rs.indexOf(best);
  if (i > 0 && i < rs.length - 1) {
    const a = rs[i - 1], c = rs[i + 1], d = a - 2 * best + c;
    if (d < 0) lag = bestL + 2.5 * (a - c) / d;
  }
  return { lagMs: lag, r: best, rAtZero: corr(0), n: use.length };
}
