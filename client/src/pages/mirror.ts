// Mirror page: talk (or stream a WAV file) and see the face speak.
//   ?demo=1            animate from a demo FAP trajectory (no server needed)
//   ?faps=51:60,52:-300 hold a fixed pose (screenshots)
//   ?server=ws://host:port  WebSocket origin (default: this page's host)
//   ?model=ID          model to use (default: the server's default model)
//   ?audio=pcm | ?opus=voip | ?kbps=32   the voice's encoding (default Opus 24 kbit/s CELT where WebCodecs has it)
import { FaceRenderer } from '../face/renderer';
import { FaceDriver } from '../face/driver';
import { PAPER_FAPS } from '../face/faps';
import { SynthClient } from '../net/synthClient';
import { CaptureClock, ContextPlayoutClock, type PlayoutClock } from '../audio/playoutClock';
import { LevelTrack } from '../audio/levelTrack';
import { startMicCapture } from '../audio/micCapture';
import { wsOrigin } from './common';
import { chooseUplink, uplinkLabel } from './uplinkChoice';
import type { OpusUplinkOptions } from '../net/audioUplink';

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;
const canvas = $<HTMLCanvasElement>('face');
const params = new URLSearchParams(location.search);
const face = new FaceRenderer(canvas, { maxPixelRatio: 2, yaw: Number(params.get('yaw') ?? 0) });
const driver = new FaceDriver(face, PAPER_FAPS);
const ui = { conn: $('st-conn'), model: $('st-model'), offset: $('st-offset'), bitrate: $('st-bitrate'), frames: $('st-frames'), error: $('st-error') };
const micButton = $<HTMLButtonElement>('mic'), wavInput = $<HTMLInputElement>('wav'), stopButton = $<HTMLButtonElement>('stop');
addEventListener('resize', () => face.resize());

const fixed = params.get('faps');
const demo = params.get('demo') === '1';
if (fixed) {
  const pairs = fixed.split(',').map((s) => s.split(':').map(Number));
  face.bindFaps(pairs.map((p) => p[0]));
  face.setFaps(pairs.map((p) => p[1]));
}

// ───── live session ─────
let ctx: AudioContext | null = null;
let client: SynthClient | null = null;
let clock: PlayoutClock | null = null;
let levels: LevelTrack | null = null;
let streamEnd = Infinity; // a file's duration (s); the microphone has no end
let mode: 'idle' | 'mic' | 'wav' = 'idle';
let stopSource: (() => void) | null = null;

const uplink = chooseUplink(params);

function newClient(inputRate: number, live: boolean, opus: OpusUplinkOptions | undefined): SynthClient {
  const c = new SynthClient({
    url: `${wsOrigin(params)}/ws/synthesize`, inputRate, modelId: params.get('model') ?? '', opus,
    fapBatchMs: params.has('batch') ? Number(params.get('batch')) : undefined, // ?batch=200: < 1 kbit/s of FAPs
    adaptiveDelay: live, // the microphone: as little delay as the frames allow; a file is played at a fixed delay
    onState: (s) => { ui.conn.textContent = s; },
    onReady: (info) => {
      ui.model.textContent = `${info.modelName || info.modelId} (${info.fapIds.join(', ')}) · ${uplinkLabel(opus)}`;
      driver.bind(info.fapIds);
      ui.error.textContent = '';
    },
    onError: (m) => { ui.error.textContent = m; },
  });
  c.playoutTimeAt = () => clock?.now() ?? 0;
  return c;
}

async function startMic(): Promise<void> {
  stop();
  const context = new AudioContext();
  ctx = context;
  const c = newClient(context.sampleRate, true, await uplink);
  client = c;
  const track = new LevelTrack(context.sampleRate);
  levels = track;
  const mic = await startMicCapture(context, {
    onBlock: (block, at) => {
      if (!clock) clock = new CaptureClock(context, at, c.playoutDelay);
      else if (clock instanceof CaptureClock) clock.delay = c.playoutDelay;
      track.push(block);
      c.pushAudio(block);
    },
  });
  c.start();
  mode = 'mic';
  driver.probe.reset();
  stopSource = () => mic.stop();
  stopButton.disabled = false;
}

async function startWav(file: File): Promise<void> {
  stop();
  const context = new AudioContext();
  ctx = context;
  const audio = await context.decodeAudioData(await file.arrayBuffer());
  const mono = audio.getChannelData(0);
  const track = new LevelTrack(audio.sampleRate, 0.01, Math.max(30, audio.duration + 1));
  track.push(mono);
  levels = track;
  streamEnd = audio.duration;
  const c = newClient(audio.sampleRate, false, await uplink);
  client = c;
  c.start();
  // wait for Ready so the playout delay is known, then play the file delayed by it while streaming in real time
  await new Promise<void>((resolve) => {
    const t = setInterval(() => { if (c.jitter) { clearInterval(t); resolve(); } }, 20);
  });
  const startAt = context.currentTime + c.playoutDelay;
  const src = context.createBufferSource();
  src.buffer = audio;
  src.connect(context.destination);
  src.start(startAt);
  clock = new ContextPlayoutClock(context, startAt);
  mode = 'wav';
  driver.probe.reset();
  // The file is sent in real time, SEND_AHEAD seconds ahead of its playback: its frames then arrive with that much
  // more headroom than a live microphone's, so a busy page or network does not make the face late.
  const SEND_AHEAD = 0.5;
  const chunk = Math.round(audio.sampleRate * 0.02);
  let sent = 0;
  const timer = setInterval(() => {
    const due = Math.min(mono.length, Math.ceil((context.currentTime - startAt + c.playoutDelay + SEND_AHEAD) * audio.sampleRate));
    while (sent < due) { const n = Math.min(chunk, due - sent); c.pushAudio(mono.subarray(sent, sent + n)); sent += n; }
    if (sent >= mono.length) { clearInterval(timer); c.end(); }
  }, 10);
  stopSource = () => { clearInterval(timer); try { src.stop(); } catch { /* not started */ } };
  stopButton.disabled = false;
}

function stop(): void {
  stopSource?.(); stopSource = null;
  client?.stop(); client = null;
  void ctx?.close(); ctx = null; clock = null; levels = null; streamEnd = Infinity;
  mode = 'idle';
  stopButton.disabled = true;
  driver.neutral();
}

const failed = (what: string) => (e: unknown) => { ui.error.textContent = `${what}: ${e instanceof Error ? e.message : e}`; };
micButton.addEventListener('click', () => { startMic().catch(failed('microphone')); });
wavInput.addEventListener('change', () => { const f = wavInput.files?.[0]; if (f) startWav(f).catch(failed('wav')); });
stopButton.addEventListener('click', stop);

// ───── status (1 Hz) ─────
let lastIn = 0, lastOut = 0;
setInterval(() => {
  if (!client) return;
  const kin = ((client.bytesIn - lastIn) * 8) / 1000, kout = ((client.bytesOut - lastOut) * 8) / 1000;
  lastIn = client.bytesIn; lastOut = client.bytesOut;
  ui.bitrate.textContent = `${kin.toFixed(2)} / ${kout.toFixed(1)} kbit/s`;
  ui.frames.textContent = String(client.framesReceived);
  const head = Number.isFinite(client.lastHeadroom) ? `headroom ${(client.lastHeadroom * 1000).toFixed(0)} ms` : '';
  const s = driver.probe.stats();
  ui.offset.textContent = s.n ? `${s.mean.toFixed(1)} ms (p95 |${s.p95abs.toFixed(1)}|)${head ? `, ${head}` : ''}` : head || '—';
}, 1000);

// ───── render loop (allocation-free) ─────
function frame(nowMs: number): void {
  if (client?.jitter && clock) {
    const audible = clock instanceof ContextPlayoutClock ? clock : null;
    driver.step(nowMs, client.jitter, clock, audible ? (t) => audible.audibleAtMs(t) : undefined, streamEnd);
  } else if (demo && !fixed) {
    const t = nowMs / 1000, v = driver.values;
    const open = Math.max(0, Math.sin(2 * Math.PI * 2.1 * t)) * (0.6 + 0.4 * Math.sin(2 * Math.PI * 0.37 * t));
    v[0] = 60 * open; v[1] = -420 * open;
    v[2] = 40 * Math.sin(2 * Math.PI * 0.5 * t); v[3] = v[2];
    face.setFaps(v);
  }
  face.render();
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);

// Hooks for the browser tests (tests/test_browser_mirror.py): read-only views of the page's state.
(window as unknown as { __mouthpiece: unknown }).__mouthpiece = {
  face, driver, ready: true,
  client: () => client,
  mode: () => mode,
  levelAt: (t: number) => levels?.levelAt(t) ?? -Infinity,
  levelEnd: () => levels?.end ?? 0,
  mouthBox: () => face.mouthBox(),
  offsets: () => ({ ...driver.probe.stats(), held: driver.probe.held, blank: driver.probe.blank, values: driver.probe.values() }),
};
