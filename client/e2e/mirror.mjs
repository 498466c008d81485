// Real-browser test of the mirror page against a real server (run by tests/test_browser_mirror.py):
//   node e2e/mirror.mjs --base http://127.0.0.1:PORT --wav F.wav [--shots DIR]
// Chromium's fake microphone plays F.wav (speech with silence before and after, looped). Phase 1 (microphone):
// the page connects, receives FAP frames, and the mouth region's pixels change while the depicted audio is
// speech and stay still while it is silence. Phase 2 (the same WAV through the file picker, played back in
// sync): the same pixel checks, and the A/V offset between when the face shows audio time t and when t is
// audible (AudioContext output timestamp). Prints one JSON line; exit code 1 on any failure.
import { checkMotion, checkPixelLag, launch, openPage, pageCrop, pageSampler, parseArgs, recordFrames, savePng, summarise } from './lib.mjs';
import { join } from 'node:path';

const args = parseArgs();
const base = args.base, wav = args.wav, shots = args.shots;
const micSeconds = Number(args['mic-seconds'] ?? 8.5), wavSeconds = Number(args['wav-seconds'] ?? 0);
if (!base || !wav) { console.error('usage: mirror.mjs --base URL --wav FILE [--shots DIR]'); process.exit(2); }

const PROBE = `() => {
  const m = window.__mouthpiece, dr = m.driver;
  const d = Number.isFinite(dr.depicted) ? dr.depicted : dr.audible;
  const lv = (a, b) => { let x = -Infinity; for (let t = a; t <= b; t += 0.01) x = Math.max(x, m.levelAt(t)); return x; };
  const ok = Number.isFinite(d) && d >= 0;
  return { d: ok ? Math.round(d * 1000) / 1000 : null, state: dr.state, aud: dr.audible,
           speech: ok && lv(d - 0.03, d + 0.03) > -35, silence: ok && d + 0.4 < m.levelEnd() && lv(d - 0.4, d + 0.4) < -60 };
}`;
const BOX = '() => window.__mouthpiece.mouthBox()';

const errors = [], failures = [], result = { base };
const t0 = Date.now();
const browser = await launch(wav);
try {
  const page = await openPage(browser, `${base}/${args.query ? `?${args.query}` : ''}`, errors);
  await page.waitForFunction(() => window.__mouthpiece?.ready === true, null, { timeout: 30000 });
  await page.waitForTimeout(300);
  if (shots) await savePng(await page.evaluate(pageCrop, { boxExpr: BOX, canvasSel: '#face' }), join(shots, 'mirror-neutral.png'));

  // ── phase 1: microphone ──
  await page.click('#mic');
  await page.waitForFunction(() => { const c = window.__mouthpiece.client(); return c && c.framesReceived > 0 && window.__mouthpiece.driver.depicted >= 0.2; }, null, { timeout: 60000 });
  result.firstFrameS = (Date.now() - t0) / 1000;
  const sampleMic = () => page.evaluate(pageSampler, { durationMs: micSeconds * 1000, intervalMs: 40, canvasSel: '#face', boxExpr: BOX, probeExpr: PROBE, keepBest: false });
  let mic = await sampleMic();
  result.mic = summarise(mic.samples);
  if (result.mic.silence < 5) {
    // Chromium's looped fake microphone sometimes yields no stretch the level track calls silence (< -60 dB for
    // 0.8 s) inside one window; sample once more, and if the live microphone still shows none, check what was seen
    // and leave the stillness-in-silence check to phase 2, whose file playback is deterministic.
    result.mic.retried = true;
    mic = { samples: mic.samples.concat((await sampleMic()).samples) };
    result.mic = { ...summarise(mic.samples), retried: true };
  }
  result.mic.frames = await page.evaluate(() => window.__mouthpiece.client().framesReceived);
  result.mic.connection = await page.textContent('#st-conn');
  result.uplink = await page.textContent('#st-model');
  failures.push(...checkMotion(result.mic, 'microphone', { requireSilence: false }));
  if (!(result.mic.frames > 50)) failures.push(`microphone: only ${result.mic.frames} FAP frames received`);
  await page.click('#stop');

  // ── phase 2: the WAV file, played back in sync with the face ──
  await page.setInputFiles('#wav', wav);
  await page.waitForFunction(() => window.__mouthpiece.mode() === 'wav', null, { timeout: 60000 });
  await page.evaluate(recordFrames, { jitterExpr: '() => window.__mouthpiece.client().jitter' });
  const wavMs = 1000 * (wavSeconds || 7) + 800;
  const played = await page.evaluate(pageSampler, { durationMs: wavMs, intervalMs: 40, canvasSel: '#face', boxExpr: BOX, probeExpr: PROBE, keepBest: Boolean(shots) });
  result.wav = summarise(played.samples);
  failures.push(...checkMotion(result.wav, 'wav'));
  const fapLog = await page.evaluate(() => window.__fapLog);
  const pixel = checkPixelLag(played.samples, fapLog, 'the mirror face');
  result.pixelLag = pixel.lag;
  failures.push(...pixel.fail);
  const off = await page.evaluate(() => window.__mouthpiece.offsets());
  const { values, ...stats } = off;
  result.offsetMs = stats;
  if (!(stats.n > 50)) failures.push(`A/V offset: only ${stats.n} frames measured`);
  else {
    // frames the buffer covers are on time by construction; the mean carries the late (held) ones
    if (!(Math.abs(stats.mean) <= 20)) failures.push(`A/V offset mean ${stats.mean.toFixed(1)} ms exceeds 20 ms (p95 |${stats.p95abs.toFixed(1)}|)`);
    if (!(stats.held <= 0.25 * stats.n)) failures.push(`${stats.held} of ${stats.n} frames were late (held)`);
  }
  result.jitter = await page.evaluate(() => ({ ...window.__mouthpiece.client().jitter.stats }));
  if (shots) {
    if (played.bestPng) await savePng(played.bestPng, join(shots, 'mirror-mid-word.png'));
    await page.setViewportSize({ width: 1000, height: 600 });
    await page.waitForTimeout(800);
    await page.screenshot({ path: join(shots, 'mirror-page.png') });
  }
  await page.click('#stop');
} catch (e) {
  failures.push(`driver: ${e.message.split('\n')[0]}`);
  try {
    const pg = browser.contexts()[0]?.pages()[0];
    if (pg) result.state = await pg.evaluate(() => {
      const m = window.__mouthpiece, c = m?.client?.();
      return { conn: document.querySelector('#st-conn')?.textContent, error: document.querySelector('#st-error')?.textContent,
               mode: m?.mode?.(), frames: c?.framesReceived, depicted: m?.driver?.depicted, audible: m?.driver?.audible, state: m?.driver?.state };
    });
  } catch { /* page gone */ }
} finally {
  await browser.close();
}
result.errors = errors;
if (errors.length) failures.push(...errors.map((e) => `page error: ${e}`));
result.failures = failures;
result.seconds = (Date.now() - t0) / 1000;
console.log(JSON.stringify(result));
process.exit(failures.length ? 1 : 0);
