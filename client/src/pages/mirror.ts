// Mirror page: talk (or stream a WAV file) and see the face speak.
//   ?demo=1            animate from a demo FAP trajectory (no server needed)
//   ?faps=51:60,52:-300 hold a fixed pose (screenshots)
//   ?server=ws://host:port  WebSocket origin (default: this page's host)
import { FaceRenderer } from '../face/renderer';
import { PAPER_FAPS } from '../face/faps';
import { SynthClient } from '../net/synthClient';
import { CaptureClock, ContextPlayoutClock, type PlayoutClock } from '../audio/playoutClock';
import workletUrl from '../audio/capture-worklet.ts?worker&url';

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;
const canvas = $<HTMLCanvasElement>('face');
const params = new URLSearchParams(location.search);
const face = new FaceRenderer(canvas, { maxPixelRatio: 2, yaw: Number(params.get('yaw') ?? 0) });
const ui = { conn: $('st-conn'), model: $('st-model'), offset: $('st-offset'), bitrate: $('st-bitrate'), frames: $('st-frames'), error: $('st-error') };
const micButton = $<HTMLButtonElement>('mic'), wavInput = $<HTMLInputElement>('wav'), stopButton = $<HTMLButtonElement>('stop');
addEventListener('resize', () => face.resize());

const fixed = params.get('faps');
const demo = params.get('demo') === '1';
let values = new Float32Array(PAPER_FAPS.length);
face.bindFaps(PAPER_FAPS);
if (fixed) {
  const pairs = fixed.split(',').map((s) => s.split(':').map(Number));
  face.bindFaps(pairs.map((p) => p[0]));
  face.setFaps(pairs.map((p) => p[1]));
}

// ───── live session ─────
let ctx: AudioContext | null = null;
let client: SynthClient | null = null;
let clock: PlayoutClock | null = null;
let stopSource: (() => void) | null = null;
let offsetSum = 0, offsetN = 0;

function wsUrl(): string {
  const server = params.get('server');
  if (server) return `${server.replace(/\/$/, '')}/ws/synthesize`;
  return `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws/synthesize`;
}

function newClient(inputRate: number): SynthClient {
  const c = new SynthClient({
    url: wsUrl(), inputRate, modelId: params.get('model') ?? '',
    onState: (s) => { ui.conn.textContent = s; },
    onReady: (info) => {
      ui.model.textContent = `${info.modelName || info.modelId} (${info.fapIds.join(', ')})`;
      face.bindFaps(info.fapIds);
      values = new Float32Array(info.fapIds.length);
      ui.error.textContent = '';
    },
    onError: (m) => { ui.error.textContent = m; },
  });
  c.playoutTimeAt = () => clock?.now() ?? 0;
  return c;
}

async function startMic(): Promise<void> {
  stop();
  ctx = new AudioContext();
  const stream = await navigator.mediaDevices.getUserMedia({ audio: { echoCancellation: true, noiseSuppression: false, autoGainControl: true, channelCount: 1 } });
  await ctx.audioWorklet.addModule(workletUrl);
  const src = ctx.createMediaStreamSource(stream);
  const node = new AudioWorkletNode(ctx, 'mouthpiece-capture', { numberOfInputs: 1, numberOfOutputs: 0, processorOptions: { blockSize: 1024, poolSize: 16 } });
  const c = newClient(ctx.sampleRate);
  client = c;
  let started = false;
  node.port.onmessage = (ev: MessageEvent) => {
    const d = ev.data as { type: string; block?: Float32Array; start?: number };
    if (d.type !== 'block' || !d.block) return;
    if (!started && ctx) { clock = new CaptureClock(ctx, ctx.currentTime - d.block.length / ctx.sampleRate, c.playoutDelay); started = true; }
    if (clock instanceof CaptureClock) clock.delay = c.playoutDelay;
    c.pushAudio(d.block);
    node.port.postMessage({ type: 'recycle', block: d.block }, [d.block.buffer]);
  };
  src.connect(node);
  c.start();
  stopSource = () => { node.port.postMessage({ type: 'stop' }); src.disconnect(); stream.getTracks().forEach((t) => t.stop()); };
  stopButton.disabled = false;
}

async function startWav(file: File): Promise<void> {
  stop();
  ctx = new AudioContext();
  const audio = await ctx.decodeAudioData(await file.arrayBuffer());
  const mono = audio.getChannelData(0);
  const c = newClient(audio.sampleRate);
  client = c;
  c.start();
  // wait for Ready so the playout delay is known, then play the file delayed by it while streaming in real time
  await new Promise<void>((resolve) => {
    const t = setInterval(() => { if (c.jitter) { clearInterval(t); resolve(); } }, 20);
  });
  const context = ctx;
  const startAt = context.currentTime + c.playoutDelay;
  const src = context.createBufferSource();
  src.buffer = audio;
  src.connect(context.destination);
  src.start(startAt);
  clock = new ContextPlayoutClock(context, startAt);
  const chunk = Math.round(audio.sampleRate * 0.02);
  let sent = 0;
  const sendStart = context.currentTime;
  const timer = setInterval(() => {
    const due = Math.min(mono.length, Math.ceil((context.currentTime - sendStart + 0.02) * audio.sampleRate));
    while (sent < due) { const n = Math.min(chunk, due - sent); c.pushAudio(mono.subarray(sent, sent + n)); sent += n; }
    if (sent >= mono.length) { clearInterval(timer); c.end(); }
  }, 10);
  stopSource = () => { clearInterval(timer); try { src.stop(); } catch { /* not started */ } };
  stopButton.disabled = false;
}

function stop(): void {
  stopSource?.(); stopSource = null;
  client?.stop(); client = null;
  void ctx?.close(); ctx = null; clock = null;
  stopButton.disabled = true;
  values.fill(0);
  face.setFaps(values);
}

micButton.addEventListener('click', () => { startMic().catch((e) => { ui.error.textContent = `microphone: ${e instanceof Error ? e.message : e}`; }); });
wavInput.addEventListener('change', () => { const f = wavInput.files?.[0]; if (f) startWav(f).catch((e) => { ui.error.textContent = `wav: ${e instanceof Error ? e.message : e}`; }); });
stopButton.addEventListener('click', stop);

// ───── status (1 Hz) ─────
let lastIn = 0, lastOut = 0;
setInterval(() => {
  if (!client) return;
  const kin = ((client.bytesIn - lastIn) * 8) / 1000, kout = ((client.bytesOut - lastOut) * 8) / 1000;
  lastIn = client.bytesIn; lastOut = client.bytesOut;
  ui.bitrate.textContent = `${kin.toFixed(2)} / ${kout.toFixed(1)} kbit/s`;
  ui.frames.textContent = String(client.framesReceived);
  const head = Number.isFinite(client.lastHeadroom) ? `, headroom ${(client.lastHeadroom * 1000).toFixed(0)} ms` : '';
  ui.offset.textContent = offsetN ? `${(offsetSum / offsetN).toFixed(1)} ms${head}` : `—${head}`;
  offsetSum = 0; offsetN = 0;
}, 1000);

// ───── render loop (allocation-free) ─────
function frame(nowMs: number): void {
  if (client?.jitter && clock) {
    const t = clock.now();
    const state = client.jitter.sample(t, values);
    // A/V offset: how far the depicted audio time is behind the audible one (0 while frames cover t)
    const depicted = state === 'interpolated' ? t : Math.min(t, client.jitter.newestTime);
    if (t >= 0 && state !== 'empty') { offsetSum += (t - depicted) * 1000; offsetN++; }
    face.setFaps(values);
  } else if (demo && !fixed) {
    const t = nowMs / 1000;
    const open = Math.max(0, Math.sin(2 * Math.PI * 2.1 * t)) * (0.6 + 0.4 * Math.sin(2 * Math.PI * 0.37 * t));
    values[0] = 60 * open; values[1] = -420 * open;
    values[2] = 40 * Math.sin(2 * Math.PI * 0.5 * t); values[3] = values[2];
    face.setFaps(values);
  }
  face.render();
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);
(window as unknown as { __mouthpiece: unknown }).__mouthpiece = { face, ready: true, client: () => client };
