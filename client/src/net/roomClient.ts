// One classroom connection (WebSocket /ws/classroom/{room}): Hello -> Ready -> Join -> RoomState, then my
// microphone audio out (AudioUplink; nothing leaves the machine while muted) and the others' Presence,
// ParticipantAudio and ParticipantFaps in, plus the FapFrames of my own face. Reconnects (ReconnectingSocket)
// and joins again; the roster is rebuilt from the new RoomState.
import { AudioUplink, type OpusUplinkOptions } from './audioUplink';
import {
  decodeServerMessage, encodeClientMessage, helloMessage, joinMessage, leaveMessage, muteMessage, WireError,
  type AudioChunk, type FapFrames, type FapStream, type Role,
} from './codec';
import { browserSocketDeps, ReconnectingSocket, type SocketLike, type SocketState, type Timers } from './reconnectingSocket';
import { Roster, type RosterChange } from './roster';

export interface RoomClientOptions {
  url: string;
  room: string;
  displayName: string;
  role: Role;
  inputRate: number;
  modelId?: string;
  fapRate?: number;
  /** FAP frames the server holds per message for me (mine and every speaker's), ms; undefined = server default. */
  fapBatchMs?: number;
  /** Send Opus (WebCodecs) instead of PCM16: check `opusSupported()` first. */
  opus?: OpusUplinkOptions;
  factory?: (url: string) => SocketLike;
  timers?: Timers;
  onState?: (state: SocketState | 'joined') => void;
  onReady?: (info: { modelId: string; modelName: string; fapStream: FapStream; latency: number; sampleRate: number; batch: number }) => void;
  onRoster?: (changes: RosterChange[], roster: Roster) => void;
  /** Another participant's chunk; `firstSample` = its place in their FAP time base (ParticipantAudio.first_sample). */
  onAudio?: (participant: number, chunk: AudioChunk, firstSample: bigint) => void;
  onFaps?: (participant: number, faps: FapFrames) => void;
  /** FAP frames of my own face; `streamStart` = my timeline sample where this connection's stream began. */
  onOwnFaps?: (faps: FapFrames, streamStart: number) => void;
  onError?: (message: string, code?: number) => void;
}

export class RoomClient {
  readonly socket: ReconnectingSocket;
  readonly roster = new Roster();
  readonly uplink: AudioUplink;
  muted = false;
  bytesIn = 0;
  /** Server's algorithmic latency for my model (s); for others only a fallback (Participant carries theirs). */
  latency = 0.1;
  /** FAP batching in effect for what I receive (s): added to every playout delay. */
  batch = 0;
  private joined = false;
  private streamStart = 0;

  constructor(private readonly opts: RoomClientOptions) {
    this.uplink = new AudioUplink(opts.inputRate, (d) => this.socket.send(d), 5, opts.opus);
    this.uplink.onError = (m) => opts.onError?.(m);
    this.socket = new ReconnectingSocket({
      url: opts.url,
      ...browserSocketDeps(opts),
      onOpen: () => this.onOpen(),
      onMessage: (d) => this.onMessage(d),
      onState: (s) => opts.onState?.(s),
      onClose: (code, reason, retry) => {
        this.joined = false;
        this.uplink.disconnect();
        if (code >= 4000) opts.onError?.(`server closed the room connection (${code}${reason ? `: ${reason}` : ''})${retry ? '; reconnecting' : ''}`, code);
      },
    });
  }

  get isJoined(): boolean { return this.joined; }

  start(): void { this.socket.start(); }

  /** Leave the room (the server closes 1000) and stop reconnecting. */
  leave(): void {
    if (this.joined) this.socket.send(encodeClientMessage(leaveMessage()));
    this.joined = false;
    const s = this.socket;
    setTimeout(() => s.stop(), 300);
  }

  /** Microphone audio at inputRate; not sent while muted. */
  pushAudio(samples: Float32Array): void {
    if (!this.muted) this.uplink.push(samples);
  }

  setMuted(muted: boolean): void {
    this.muted = muted;
    if (this.joined) this.socket.send(encodeClientMessage(muteMessage(muted)));
  }

  private onOpen(): void {
    this.joined = false;
    this.uplink.reset();
    this.streamStart = this.uplink.sentSamples;
    this.socket.send(encodeClientMessage(helloMessage({ modelId: this.opts.modelId, sampleRate: 0, fapRate: this.opts.fapRate ?? 25, fapBatchMs: this.opts.fapBatchMs, encoding: this.uplink.encoding })));
  }

  private onMessage(raw: unknown): void {
    const data = raw instanceof ArrayBuffer ? new Uint8Array(raw) : raw instanceof Uint8Array ? raw : null;
    if (!data) { this.opts.onError?.('server sent a text frame; the protocol is binary'); return; }
    this.bytesIn += data.length;
    let msg;
    try {
      msg = decodeServerMessage(data);
    } catch (e) {
      this.opts.onError?.(e instanceof WireError ? `bad message from server: ${e.message}` : String(e));
      return;
    }
    const m = msg.message;
    switch (m.case) {
      case 'ready': {
        const r = m.value;
        this.latency = r.algorithmicLatencySamples / r.sampleRate;
        this.batch = r.fapBatchMs / 1000;
        this.opts.onReady?.({ modelId: r.modelId, modelName: r.modelName, fapStream: r.faps!, latency: this.latency, sampleRate: r.sampleRate, batch: this.batch });
        this.socket.send(encodeClientMessage(joinMessage({ room: this.opts.room, displayName: this.opts.displayName, role: this.opts.role })));
        if (this.muted) this.socket.send(encodeClientMessage(muteMessage(true)));
        this.uplink.configure(r.sampleRate, r.maxAudioChunkSamples);
        break;
      }
      case 'roomState':
        this.joined = true;
        this.opts.onState?.('joined');
        this.opts.onRoster?.(this.roster.reset(m.value.room, m.value.participantId, m.value.participants), this.roster);
        break;
      case 'presence': {
        const change = this.roster.apply(m.value);
        if (change) this.opts.onRoster?.([change], this.roster);
        break;
      }
      case 'participantAudio':
        if (m.value.audio) this.opts.onAudio?.(m.value.participant, m.value.audio, m.value.firstSample);
        break;
      case 'participantFaps':
        if (m.value.faps) this.opts.onFaps?.(m.value.participant, m.value.faps);
        break;
      case 'faps':
        this.opts.onOwnFaps?.(m.value, this.streamStart);
        break;
      case 'error':
        this.opts.onError?.(m.value.message, m.value.code);
        break;
      default:
        break;
    }
  }
}
