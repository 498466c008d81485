// Classroom page (/classroom/{room}): join with a name and a role; one avatar per participant with their name;
// live presence; mute; who is speaking. My microphone goes to the server (AudioWorklet capture, as the mirror);
// every other participant's relayed voice is played and their face animated from their FAP frames against
// their audio playout clock (RemoteStream). My own tile shows my face from the frames the server computes.
//   ?server=ws://host:port  WebSocket origin     ?model=ID  my model     ?name=..&role=teacher  prefill the form
//   ?batch=200  FAP frames per message I receive (ms; < 1 kbit/s per speaker, 200 ms more delay)
//   ?audio=pcm | ?opus=voip | ?kbps=32  my voice's encoding (default Opus 24 kbit/s CELT where WebCodecs has it)
import { CaptureClock } from '../audio/playoutClock';
import { LevelTrack } from '../audio/levelTrack';
import { startMicCapture, type MicCapture } from '../audio/micCapture';
import { FapDecoder, Role, SampleEncoding, type FapStream } from '../net/codec';
import { JitterBuffer } from '../net/jitterBuffer';
import { RemoteStream } from '../net/remoteStream';
import { RoomClient } from '../net/roomClient';
import type { Member, RosterChange } from '../net/roster';
import { wsOrigin } from './common';
import { chooseUplink } from './uplinkChoice';
import { Tile } from './tile';

const $ = <T extends HTMLElement>(id: string) => document.getElementById(id) as T;
const params = new URLSearchParams(location.search);
const pathRoom = /^\/classroom\/([A-Za-z0-9_-]{1,64})\/?$/.exec(location.pathname)?.[1];
const room = pathRoom ?? params.get('room') ?? 'lobby';
const form = $<HTMLFormElement>('join'), nameInput = $<HTMLInputElement>('name'), roleInput = $<HTMLSelectElement>('role');
const joinButton = $<HTMLButtonElement>('join-button'), muteButton = $<HTMLButtonElement>('mute'), leaveButton = $<HTMLButtonElement>('leave');
const status = $('room-status'), errorEl = $('room-error'), rosterEl = $('roster');
$('room-name').textContent = `· ${room}`;
nameInput.value = params.get('name') ?? '';
if (params.get('role') === 'teacher') roleInput.value = 'teacher';

const SPEAKING_DBFS = -42;

interface Remote { member: Member; tile: Tile; stream: RemoteStream | null }

let ctx: AudioContext | null = null;
let client: RoomClient | null = null;
let mic: MicCapture | null = null;
let self: Tile | null = null;
let selfLevels: LevelTrack | null = null;
const own = { decoder: null as FapDecoder | null, jitter: null as JitterBuffer | null, clock: null as CaptureClock | null, rate: 16000, resync: true };
const remotes = new Map<number, Remote>();

function describe(m: Member): string { return `${m.name} (${m.role})`; }

function showStatus(): void {
  if (!client) { status.textContent = 'Not joined.'; return; }
  const names = [...remotes.values()].map((r) => describe(r.member));
  status.textContent = client.isJoined
    ? `In room ${room} as ${nameInput.value}${client.muted ? ' (muted)' : ''}. ${names.length ? `With: ${names.join(', ')}.` : 'Nobody else is here yet.'}`
    : 'Connecting…';
}

function onRoster(changes: RosterChange[]): void {
  for (const { kind, member } of changes) {
    const known = remotes.get(member.id);
    if (kind === 'left') {
      if (known) { known.tile.remove(); known.stream?.close(); remotes.delete(member.id); }
      continue;
    }
    if (!known) {
      const tile = new Tile(rosterEl, String(member.id), member.name, member.role);
      const r: Remote = { member, tile, stream: null };
      remotes.set(member.id, r);
      ensureStream(r, member.faps);
    } else {
      known.member = member;
      known.tile.update(member.name, member.role, member.muted, member.speaking);
      ensureStream(known, member.faps);
    }
  }
  requestAnimationFrame(() => { self?.resize(); for (const r of remotes.values()) r.tile.resize(); }); // the grid reflowed
  showStatus();
}

function ensureStream(r: Remote, faps: FapStream | undefined): void {
  if (r.stream || !faps || !ctx || !client) return;
  try {
    // their own model's latency (Participant.algorithmic_latency_samples); mine only if the server did not say
    // + the batching of the frames I receive (Ready.fap_batch_ms), as the mirror adds it
    r.stream = new RemoteStream(ctx, faps, r.member.audioRate, (r.member.latency || client.latency) + client.batch, 0.06,
      r.member.audioEncoding);
    r.tile.driver.bind(r.stream.fapIds);
  } catch (e) {
    errorEl.textContent = `participant ${r.member.name}: ${e instanceof Error ? e.message : e}`;
  }
}

async function join(): Promise<void> {
  const name = nameInput.value.trim();
  if (!name) { errorEl.textContent = 'Enter a display name.'; return; }
  errorEl.textContent = '';
  joinButton.disabled = true; nameInput.disabled = true; roleInput.disabled = true;
  const context = new AudioContext();
  ctx = context;
  void context.resume();
  const role = roleInput.value === 'teacher' ? Role.TEACHER : Role.STUDENT;
  self = new Tile(rosterEl, 'self', `${name} (you)`, roleInput.value, true);
  selfLevels = new LevelTrack(context.sampleRate, 0.01, 10);
  const c = new RoomClient({
    url: `${wsOrigin(params)}/ws/classroom/${room}`, room, displayName: name, role, inputRate: context.sampleRate,
    modelId: params.get('model') ?? '',
    fapBatchMs: params.has('batch') ? Number(params.get('batch')) : undefined,
    opus: await chooseUplink(params),
    onState: () => showStatus(),
    onReady: (info) => {
      own.decoder = new FapDecoder(info.fapStream);
      own.jitter = new JitterBuffer({ nFaps: info.fapStream.fapIds.length, capacity: 512 });
      own.rate = info.sampleRate;
      own.resync = true;
      self?.driver.bind(info.fapStream.fapIds);
      for (const r of remotes.values()) ensureStream(r, r.member.faps);
    },
    onRoster: (changes) => onRoster(changes),
    onAudio: (id, chunk, firstSample) => remotes.get(id)?.stream?.onAudio(chunk, firstSample),
    onFaps: (id, faps) => remotes.get(id)?.stream?.onFaps(faps),
    onOwnFaps: (faps, streamStart) => {
      const got = own.decoder?.push(faps);
      if (!got || !own.decoder || !own.jitter) return;
      const n = own.decoder.nFaps;
      for (let i = 0; i < got.values.length / n; i++) {
        own.jitter.push((streamStart + own.decoder.frameSample(got.firstFrame + i)) / own.rate, got.values, i * n);
      }
    },
    onError: (m) => { errorEl.textContent = m; },
  });
  client = c;
  try {
    mic = await startMicCapture(context, {
      onBlock: (block, at) => {
        selfLevels?.push(block);
        if (c.muted) { own.resync = true; return; }
        if (own.resync && c.uplink.isReady) {
          // my face's clock: the captured block at context time `at` is the next sample of my sent stream
          const start = at - c.uplink.sentSamples / c.uplink.modelRate;
          if (own.clock) { own.clock.startAt = start; own.jitter?.rewind(own.clock.now()); } else own.clock = new CaptureClock(context, start, c.latency + 0.06);
          own.resync = false;
        }
        c.pushAudio(block);
      },
    });
  } catch (e) {
    errorEl.textContent = `microphone unavailable (${e instanceof Error ? e.message : e}): you can listen but not speak`;
  }
  c.start();
  muteButton.disabled = false; leaveButton.disabled = false;
  showStatus();
}

function leave(): void {
  client?.leave(); client = null;
  mic?.stop(); mic = null;
  for (const r of remotes.values()) { r.tile.remove(); r.stream?.close(); }
  remotes.clear();
  self?.remove(); self = null;
  void ctx?.close(); ctx = null;
  own.decoder = null; own.jitter = null; own.clock = null;
  joinButton.disabled = false; nameInput.disabled = false; roleInput.disabled = false;
  muteButton.disabled = true; leaveButton.disabled = true;
  muteButton.textContent = 'Mute'; muteButton.setAttribute('aria-pressed', 'false');
  showStatus();
}

form.addEventListener('submit', (ev) => { ev.preventDefault(); join().catch((e) => { errorEl.textContent = String(e); }); });
muteButton.addEventListener('click', () => {
  if (!client) return;
  client.setMuted(!client.muted);
  muteButton.textContent = client.muted ? 'Unmute' : 'Mute';
  muteButton.setAttribute('aria-pressed', String(client.muted));
  self?.setMuted(client.muted);
  showStatus();
});
leaveButton.addEventListener('click', leave);
addEventListener('resize', () => { self?.resize(); for (const r of remotes.values()) r.tile.resize(); });
addEventListener('pagehide', () => client?.leave());

// ───── render loop ─────
function frame(nowMs: number): void {
  if (self) {
    if (own.jitter && own.clock) self.driver.step(nowMs, own.jitter, own.clock);
    self.setSpeaking(!client?.muted && (selfLevels?.maxLevel(selfLevels.end - 0.25, selfLevels.end) ?? -Infinity) > SPEAKING_DBFS);
    self.face.render();
  }
  for (const r of remotes.values()) {
    const s = r.stream;
    if (s) {
      const player = s.player;
      r.tile.driver.step(nowMs, s.jitter, player, (x) => player.audibleAtMs(x), player.samples / player.rate);
      const heard = player.now();
      const loud = player.levels.maxLevel(heard - 0.25, heard) > SPEAKING_DBFS;
      r.tile.setSpeaking(!r.member.muted && (loud || r.member.speaking));
    }
    r.tile.face.render();
  }
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);

// Hooks for the browser tests (tests/test_browser_classroom.py): read-only views of the page's state.
(window as unknown as { __classroom: unknown }).__classroom = {
  ready: true,
  room,
  joined: () => client?.isJoined ?? false,
  selfId: () => client?.roster.selfId ?? -1,
  uplink: () => (client ? { encoding: client.uplink.opus ? 'opus' : 'pcm16', bytesOut: client.uplink.bytesOut, sentSamples: client.uplink.sentSamples } : null),
  participants: () => [...remotes.values()].map((r) => ({
    id: r.member.id, name: r.member.name, role: r.member.role, muted: r.member.muted, speaking: r.tile.el.classList.contains('speaking'),
    label: r.tile.el.querySelector('figcaption')?.textContent ?? '',
    chunks: r.stream?.player.chunks ?? 0, frames: r.stream?.frames ?? 0, stale: r.stream?.stale ?? 0, lost: r.stream?.lost ?? 0, lostSamples: r.stream?.lostSamples ?? 0,
    latency: r.stream?.latency ?? NaN,
    encoding: r.member.audioEncoding === SampleEncoding.OPUS ? 'opus' : 'pcm16', badPackets: r.stream?.badPackets ?? 0, decodeLag: r.stream?.decodeLag ?? 0,
    reanchors: r.stream?.player.scheduler.reanchors ?? 0, delay: r.stream?.player.scheduler.delay ?? NaN,
    jitter: r.stream ? { ...r.stream.jitter.stats } : null,
  })),
  tile: (id: number) => remotes.get(id)?.tile ?? null,
  stream: (id: number) => remotes.get(id)?.stream ?? null,
  offsets: (id: number) => {
    const p = remotes.get(id)?.tile.driver.probe;
    return p ? { ...p.stats(), held: p.held, blank: p.blank } : null;
  },
};
