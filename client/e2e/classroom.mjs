// Real-browser test of the classroom page against a real server (run by tests/test_browser_classroom.py):
//   node e2e/classroom.mjs --base http://127.0.0.1:PORT --speech SPEECH.wav --silence SILENCE.wav [--shots DIR]
// Two browser processes (the fake microphone is per process): A (Ada, teacher) whose microphone plays speech,
// B (Bea, student) whose microphone is silent, in one room. Checks: presence shows both names on both pages;
// B receives Ada's audio and FAP frames, Ada's avatar mouth moves in B's page (pixels) while Ada's audio heard
// in B is speech and is still in her silences; the speaking indicator follows; mute and leave reach B.
// Prints one JSON line; exit code 1 on any failure.
import { join } from 'node:path';
import { checkMotion, checkPixelLag, launch, openPage, pageSampler, parseArgs, recordFrames, savePng, summarise } from './lib.mjs';

const args = parseArgs();
const { base, speech, silence, shots } = args;
const room = args.room ?? `e2e${Date.now() % 100000}`;
const seconds = Number(args.seconds ?? 8);
if (!base || !speech || !silence) { console.error('usage: classroom.mjs --base URL --speech WAV --silence WAV'); process.exit(2); }

const errors = [], failures = [], result = { base, room };
const t0 = Date.now();
const browserA = await launch(speech), browserB = await launch(silence);
const ok = (cond, msg) => { if (!cond) failures.push(msg); return cond; };

async function joinAs(browser, name, role, label, query = args.query) {
  const page = await openPage(browser, `${base}/classroom/${room}${query ? `?${query}` : ''}`, errors, label);
  await page.waitForFunction(() => window.__classroom?.ready === true, null, { timeout: 30000 });
  await page.fill('#name', name);
  await page.selectOption('#role', role);
  await page.click('#join-button');
  await page.waitForFunction(() => window.__classroom.joined(), null, { timeout: 60000 });
  return page;
}
const names = (page) => page.evaluate(() => window.__classroom.participants().map((p) => `${p.name} (${p.role})`));

try {
  const pageB = await joinAs(browserB, 'Bea', 'student', 'B: ', args['query-b'] ?? args.query);
  const pageA = await joinAs(browserA, 'Ada', 'teacher', 'A: ');
  result.joinedS = (Date.now() - t0) / 1000;
  await pageB.waitForFunction(() => window.__classroom.participants().some((p) => p.name === 'Ada'), null, { timeout: 15000 });
  await pageA.waitForFunction(() => window.__classroom.participants().some((p) => p.name === 'Bea'), null, { timeout: 15000 });
  result.presence = { A: await names(pageA), B: await names(pageB), statusA: await pageA.textContent('#room-status'), statusB: await pageB.textContent('#room-status') };
  ok(result.presence.B.includes('Ada (teacher)'), `B's roster lacks Ada (teacher): ${result.presence.B}`);
  ok(result.presence.A.includes('Bea (student)'), `A's roster lacks Bea (student): ${result.presence.A}`);
  ok(result.presence.statusB.includes('Ada (teacher)') && result.presence.statusA.includes('Bea (student)'), 'room status lines do not name the other participant');
  const labels = await pageB.$$eval('.tile figcaption .name', (els) => els.map((e) => e.textContent));
  ok(labels.includes('Ada') && labels.some((l) => l.startsWith('Bea')), `B's tiles are labelled ${JSON.stringify(labels)}`);

  const adaId = await pageB.evaluate(() => window.__classroom.participants().find((p) => p.name === 'Ada').id);
  await pageB.waitForFunction((id) => { const p = window.__classroom.participants().find((q) => q.id === id); return p && p.chunks > 20 && p.frames > 10; }, adaId, { timeout: 60000 });
  result.firstMediaS = (Date.now() - t0) / 1000;
  result.uplinkA = await pageA.evaluate(() => window.__classroom.uplink());

  // Ada's mouth in B's page, sampled against the audio B hears of her
  const probe = `() => {
    const c = window.__classroom, s = c.stream(${adaId}), dr = c.tile(${adaId}).driver, lv = s.player.levels;
    const d = Number.isFinite(dr.depicted) ? dr.depicted : dr.audible, okd = Number.isFinite(d) && d >= 0;
    const mx = (a, b) => { let x = -Infinity; for (let t = a; t <= b; t += 0.01) x = Math.max(x, lv.levelAt(t)); return x; };
    const p = c.participants().find((q) => q.id === ${adaId});
    return { d: okd ? Math.round(d * 1000) / 1000 : null, state: dr.state, aud: dr.audible, indicator: p.speaking,
             level: okd ? Math.round(mx(d - 0.03, d + 0.03)) : null, heard: Math.round(lv.end * 100) / 100,
             speech: okd && mx(d - 0.03, d + 0.03) > -35, silence: okd && d + 0.4 < lv.end && mx(d - 0.4, d + 0.4) < -60 };
  }`;
  await pageB.evaluate(recordFrames, { jitterExpr: `() => window.__classroom.stream(${adaId}).jitter` });
  const sampled = await pageB.evaluate(pageSampler, {
    durationMs: seconds * 1000, intervalMs: 40, canvasSel: `#tile-${adaId} canvas`,
    boxExpr: `() => window.__classroom.tile(${adaId}).face.mouthBox()`, probeExpr: probe, keepBest: Boolean(shots),
  });
  result.mouth = summarise(sampled.samples);
  failures.push(...checkMotion(result.mouth, "Ada's avatar in B's page"));
  const ind = sampled.samples.map((s) => s.indicator);
  result.indicator = { on: ind.filter(Boolean).length, off: ind.filter((x) => !x).length };
  ok(result.indicator.on > 3 && result.indicator.off > 3, `speaking indicator for Ada never changed (on ${result.indicator.on}, off ${result.indicator.off})`);
  const pixel = checkPixelLag(sampled.samples, await pageB.evaluate(() => window.__fapLog), 'Ada in B');
  result.pixelLag = pixel.lag;
  failures.push(...pixel.fail);
  result.ada = await pageB.evaluate((id) => window.__classroom.participants().find((p) => p.id === id), adaId);
  result.offsetMs = await pageB.evaluate((id) => window.__classroom.offsets(id), adaId);
  ok(result.offsetMs && result.offsetMs.n > 30, `A/V offset: only ${result.offsetMs?.n} frames measured`);
  if (result.offsetMs?.n) {
    ok(Math.abs(result.offsetMs.mean) <= 20, `A/V offset mean ${result.offsetMs.mean.toFixed(1)} ms exceeds 20 ms (p95 |${result.offsetMs.p95abs.toFixed(1)}|)`);
    ok(result.offsetMs.held <= 0.25 * result.offsetMs.n, `${result.offsetMs.held} of ${result.offsetMs.n} frames of Ada were late (held)`);
  }
  if (shots) {
    if (sampled.bestPng) await savePng(sampled.bestPng, join(shots, 'classroom-remote-mid-word.png'));
    await pageB.setViewportSize({ width: 1000, height: 560 });
    await pageB.waitForTimeout(800);
    await pageB.screenshot({ path: join(shots, 'classroom-page.png') });
  }

  // mute / unmute reach B; leave removes Ada from B's page
  await pageA.click('#mute');
  await pageB.waitForFunction((id) => window.__classroom.participants().find((p) => p.id === id)?.muted === true, adaId, { timeout: 10000 })
    .then(() => { result.muteSeen = true; }, () => ok(false, 'B never saw Ada muted'));
  await pageA.click('#mute');
  await pageB.waitForFunction((id) => window.__classroom.participants().find((p) => p.id === id)?.muted === false, adaId, { timeout: 10000 })
    .then(() => { result.unmuteSeen = true; }, () => ok(false, 'B never saw Ada unmuted'));
  await pageA.click('#leave');
  await pageB.waitForFunction((id) => !window.__classroom.participants().some((p) => p.id === id), adaId, { timeout: 10000 })
    .then(() => { result.leaveSeen = true; }, () => ok(false, 'Ada still in B\'s roster 10 s after leaving'));
  result.presenceAfterLeave = await names(pageB);
} catch (e) {
  failures.push(`driver: ${e.message.split('\n')[0]}`);
  try {
    for (const [k, b] of [['A', browserA], ['B', browserB]]) {
      const pg = b.contexts()[0]?.pages()[0];
      if (pg) result[`state${k}`] = await pg.evaluate(() => ({ status: document.querySelector('#room-status')?.textContent, error: document.querySelector('#room-error')?.textContent, participants: window.__classroom?.participants() }));
    }
  } catch { /* pages gone */ }
} finally {
  await Promise.all([browserA.close(), browserB.close()]);
}
result.errors = errors;
if (errors.length) failures.push(...errors.map((e) => `page error: ${e}`));
result.failures = failures;
result.seconds = (Date.now() - t0) / 1000;
console.log(JSON.stringify(result));
process.exit(failures.length ? 1 : 0);
