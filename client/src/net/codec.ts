// The wire codec: envelopes (generated from proto/mouthpiece/v1/stream.proto by protoc-gen-es), their
// validation, the FAP payload coding (quantisation, keyframe + zigzag/Rice-coded deltas) and PCM16 packing.
// Mirror of server/mouthpiece/wire/codec.py; both are checked against proto/vectors.
import { create, fromBinary, toBinary } from '@bufbuild/protobuf';
import {
  ClientMessageSchema, ErrorCode, FapFramesSchema, HelloSchema, Role, SampleEncoding, ServerMessageSchema,
  type AudioChunk, type ClientMessage, type FapFrames, type FapStream, type Hello, type Participant, type Presence,
  type ServerMessage, Presence_Event,
} from './gen/mouthpiece/v1/stream_pb';
import { MAX_OPUS_PACKET_BYTES, opusSamplesAt, parseOpusPacket } from './opus';

export { ErrorCode, SampleEncoding, Role, Presence_Event as PresenceEvent };
export type { AudioChunk, ClientMessage, ServerMessage, FapFrames, FapStream, Hello, Participant, Presence };

export const PROTOCOL_VERSION = 1;
export const MAX_MESSAGE_BYTES = 65536;
export const MAX_AUDIO_CHUNK_SAMPLES = 16384;
export const MAX_FAP_FRAMES_PER_MESSAGE = 1024;
export const MAX_QUANTISED = 2 ** 30 - 1;
const MIN_SAMPLE_RATE = 8000, MAX_SAMPLE_RATE = 48000, MAX_FAP_RATE = 200, MAX_FAP_BATCH_MS = 1000;
const RICE_K_BITS = 5, MAX_RICE_K = 31;

/** A malformed or disallowed message; `code` is the proto ErrorCode, the close code is 4000 + code. */
export class WireError extends Error {
  constructor(readonly code: ErrorCode, message: string) {
    super(message);
    this.name = 'WireError';
  }
  get closeCode(): number { return 4000 + this.code; }
}

const hex = (b: Uint8Array) => Array.from(b.subarray(0, 8), (x) => x.toString(16).padStart(2, '0')).join('');

function parse<T extends ClientMessage | ServerMessage>(schema: typeof ClientMessageSchema | typeof ServerMessageSchema, data: Uint8Array, what: string): T {
  if (data.length > MAX_MESSAGE_BYTES) throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `message of ${data.length} bytes exceeds the limit of ${MAX_MESSAGE_BYTES} bytes`);
  if (data.length === 0) throw new WireError(ErrorCode.BAD_MESSAGE, `empty frame: a ${what} has exactly one message case set`);
  let msg: T;
  try {
    msg = fromBinary(schema as typeof ClientMessageSchema, data) as T;
  } catch {
    throw new WireError(ErrorCode.BAD_MESSAGE, `${data.length} bytes starting ${hex(data)} are not a valid ${what}`);
  }
  if (msg.message.case === undefined) throw new WireError(ErrorCode.BAD_MESSAGE, `${what} has no known message case`);
  return msg;
}

// ───────────── envelopes ─────────────

export function encodeClientMessage(msg: ClientMessage): Uint8Array {
  if (msg.message.case === undefined) throw new Error('ClientMessage has no message case set');
  const data = toBinary(ClientMessageSchema, msg);
  if (data.length > MAX_MESSAGE_BYTES) throw new Error(`ClientMessage.${msg.message.case} is ${data.length} bytes, above ${MAX_MESSAGE_BYTES}`);
  return data;
}

export function encodeServerMessage(msg: ServerMessage): Uint8Array {
  if (msg.message.case === undefined) throw new Error('ServerMessage has no message case set');
  return toBinary(ServerMessageSchema, msg);
}

/** Bytes of one frame -> a validated ClientMessage (the client uses it for tests and loopback tools). `audio`: the
 * connection's encoding (its Hello) and the rate it decodes at; AudioChunks are checked as PCM16LE or Opus. */
export function decodeClientMessage(data: Uint8Array, audio: { encoding: SampleEncoding; sampleRate: number } = { encoding: SampleEncoding.PCM16LE, sampleRate: 16000 }): ClientMessage {
  const msg = parse<ClientMessage>(ClientMessageSchema, data, 'ClientMessage');
  const m = msg.message;
  if (m.case === 'hello') validateHello(m.value);
  else if (m.case === 'audio' && audio.encoding === SampleEncoding.OPUS) validateOpusChunk(m.value.sequence, m.value.samples, audio.sampleRate);
  else if (m.case === 'audio') validateAudioSamples(m.value.sequence, m.value.samples.length);
  else if (m.case === 'join') {
    if (!/^[A-Za-z0-9_-]{1,64}$/.test(m.value.room)) throw new WireError(ErrorCode.BAD_MESSAGE, `Join.room ${JSON.stringify(m.value.room.slice(0, 80))} must be 1-64 characters of A-Z a-z 0-9 _ -`);
    const name = m.value.displayName;
    if (!name.trim() || [...name].length > 64) throw new WireError(ErrorCode.BAD_MESSAGE, `Join.display_name ${JSON.stringify(name.slice(0, 80))} must be 1-64 printable characters`);
    if (m.value.role !== Role.STUDENT && m.value.role !== Role.TEACHER) throw new WireError(ErrorCode.BAD_MESSAGE, `Join.role ${m.value.role} must be ROLE_STUDENT (1) or ROLE_TEACHER (2)`);
  }
  return msg;
}

/** Bytes of one frame -> a ServerMessage (structural checks; FAP values need the stream's FapStream). */
export function decodeServerMessage(data: Uint8Array): ServerMessage {
  const msg = parse<ServerMessage>(ServerMessageSchema, data, 'ServerMessage');
  const m = msg.message;
  if (m.case === 'ready') checkFapStream(m.value.faps);
  else if (m.case === 'faps' && m.value.nFrames > MAX_FAP_FRAMES_PER_MESSAGE) {
    throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `FapFrames.n_frames ${m.value.nFrames} exceeds ${MAX_FAP_FRAMES_PER_MESSAGE}`);
  }
  return msg;
}

export function validateHello(h: Hello): void {
  if (h.protocolVersion === 0) throw new WireError(ErrorCode.PROTOCOL_VERSION, `Hello.protocol_version is missing (0); this side speaks ${PROTOCOL_VERSION}`);
  if (h.protocolVersion !== PROTOCOL_VERSION) throw new WireError(ErrorCode.PROTOCOL_VERSION, `Hello.protocol_version ${h.protocolVersion} is not supported; this side speaks ${PROTOCOL_VERSION}`);
  if (h.encoding !== SampleEncoding.PCM16LE && h.encoding !== SampleEncoding.OPUS) throw new WireError(ErrorCode.UNSUPPORTED_ENCODING, `Hello.encoding ${SampleEncoding[h.encoding] ?? h.encoding} is unknown; send SAMPLE_ENCODING_PCM16LE (1) or SAMPLE_ENCODING_OPUS (2)`);
  if (h.sampleRate && (h.sampleRate < MIN_SAMPLE_RATE || h.sampleRate > MAX_SAMPLE_RATE)) throw new WireError(ErrorCode.UNSUPPORTED_SAMPLE_RATE, `Hello.sample_rate ${h.sampleRate} Hz is outside ${MIN_SAMPLE_RATE}..${MAX_SAMPLE_RATE} Hz (or 0)`);
  if (!Number.isFinite(h.fapRate) || h.fapRate < 0 || h.fapRate > MAX_FAP_RATE) throw new WireError(ErrorCode.UNSUPPORTED_FAP_RATE, `Hello.fap_rate ${h.fapRate} is outside 0..${MAX_FAP_RATE} fps`);
  if (h.fapBatchMs !== undefined && !(Number.isFinite(h.fapBatchMs) && h.fapBatchMs >= 0 && h.fapBatchMs <= MAX_FAP_BATCH_MS)) {
    throw new WireError(ErrorCode.BAD_MESSAGE, `Hello.fap_batch_ms ${h.fapBatchMs} is outside 0 (every frame at once)..${MAX_FAP_BATCH_MS} ms`);
  }
}

function validateAudioSamples(sequence: number, nBytes: number): void {
  if (nBytes === 0) throw new WireError(ErrorCode.BAD_MESSAGE, `AudioChunk ${sequence} has no samples`);
  if (nBytes % 2) throw new WireError(ErrorCode.BAD_MESSAGE, `AudioChunk ${sequence} has ${nBytes} bytes; PCM16 needs an even byte count`);
  if (nBytes / 2 > MAX_AUDIO_CHUNK_SAMPLES) throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `AudioChunk ${sequence} has ${nBytes / 2} samples; at most ${MAX_AUDIO_CHUNK_SAMPLES}`);
}

/** One mono Opus packet of 2.5-120 ms whose frame layout parses (what the server checks before decoding it). */
export function validateOpusChunk(sequence: number, packet: Uint8Array, sampleRate: number, maxSamples = MAX_AUDIO_CHUNK_SAMPLES): number {
  if (packet.length === 0) throw new WireError(ErrorCode.BAD_MESSAGE, `AudioChunk ${sequence} is empty; an Opus chunk holds one packet (>= 1 byte)`);
  if (packet.length > MAX_OPUS_PACKET_BYTES) throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `AudioChunk ${sequence} is ${packet.length} bytes; an Opus packet has at most ${MAX_OPUS_PACKET_BYTES}`);
  const info = parseOpusPacket(packet);
  if (typeof info === 'string') throw new WireError(ErrorCode.BAD_MESSAGE, `AudioChunk ${sequence} (${packet.length} bytes starting ${hex(packet)}) is not an Opus packet: ${info}`);
  if (info.stereo) throw new WireError(ErrorCode.BAD_MESSAGE, `AudioChunk ${sequence} is a stereo Opus packet; the stream is mono`);
  const n = opusSamplesAt(info, sampleRate);
  if (n > maxSamples) throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `AudioChunk ${sequence} decodes to ${n} samples; at most ${maxSamples}`);
  return n;
}

/** A FapStream is usable: ids 1..68 unique, one unit and one positive integer step per id, positive time base. */
export function checkFapStream(s: FapStream | undefined): asserts s is FapStream {
  if (!s) throw new WireError(ErrorCode.BAD_MESSAGE, 'FapStream missing');
  const n = s.fapIds.length;
  const bad = (why: string) => { throw new WireError(ErrorCode.BAD_MESSAGE, `FapStream: ${why}`); };
  if (n === 0) bad('a FAP stream needs at least one FAP id');
  if (new Set(s.fapIds).size !== n) bad(`FAP ids ${s.fapIds.join(',')} contain duplicates`);
  if (s.units.length !== n || s.quantSteps.length !== n) bad(`got ${n} FAP ids, ${s.units.length} units and ${s.quantSteps.length} quantisation steps`);
  s.fapIds.forEach((id, i) => {
    if (id < 1 || id > 68) bad(`FAP id ${id} is not an MPEG-4 FAP (1..68)`);
    if (!(s.quantSteps[i] >= 1)) bad(`FAP ${id}: quantisation step ${s.quantSteps[i]} is not a positive integer`);
  });
  if (s.sampleRate < 1) bad(`sample_rate ${s.sampleRate} must be positive`);
  if (s.framePeriodSamples < 1) bad(`frame_period_samples ${s.framePeriodSamples} must be positive`);
}

// ───────────── builders ─────────────

/** `fapBatchMs`: FAP frames the server holds per message, in ms (undefined = the server's default, 0 = none). */
export function helloMessage(opts: { modelId?: string; sampleRate: number; fapRate?: number; fapBatchMs?: number; encoding?: SampleEncoding }): ClientMessage {
  const hello = create(HelloSchema, { protocolVersion: PROTOCOL_VERSION, modelId: opts.modelId ?? '', sampleRate: opts.sampleRate, encoding: opts.encoding ?? SampleEncoding.PCM16LE, fapRate: opts.fapRate ?? 0 });
  if (opts.fapBatchMs !== undefined) hello.fapBatchMs = opts.fapBatchMs;
  return create(ClientMessageSchema, { message: { case: 'hello', value: hello } });
}

export function audioMessage(sequence: number, samples: Uint8Array): ClientMessage {
  return create(ClientMessageSchema, { message: { case: 'audio', value: { sequence, samples } } });
}

export function joinMessage(opts: { room: string; displayName: string; role: Role }): ClientMessage {
  return create(ClientMessageSchema, { message: { case: 'join', value: { room: opts.room, displayName: opts.displayName, role: opts.role } } });
}

export function muteMessage(muted: boolean): ClientMessage {
  return create(ClientMessageSchema, { message: { case: 'mute', value: { muted } } });
}

export function leaveMessage(): ClientMessage {
  return create(ClientMessageSchema, { message: { case: 'leave', value: {} } });
}

export function endMessage(): ClientMessage {
  return create(ClientMessageSchema, { message: { case: 'end', value: {} } });
}

// ───────────── FAP payload: zigzag + Rice ─────────────

export function zigzagEncode(d: number): number {
  return d >= 0 ? 2 * d : -2 * d - 1;
}

export function zigzagDecode(u: number): number {
  return u % 2 === 0 ? u / 2 : -(u + 1) / 2;
}

class BitReader {
  pos = 0;
  constructor(private readonly data: Uint8Array) {}
  get nbits(): number { return 8 * this.data.length; }
  bit(): number {
    const b = (this.data[this.pos >>> 3] >>> (7 - (this.pos & 7))) & 1;
    this.pos++;
    return b;
  }
  bits(k: number): number {
    let v = 0;
    for (let i = 0; i < k; i++) v = v * 2 + this.bit();
    return v;
  }
}

/** Inverse of the Rice coder: `nValues` values for each of `nChannels` channels, channel-major in the stream, returned frame-major. */
export function riceDecode(data: Uint8Array, nValues: number, nChannels: number): Float64Array {
  const out = new Float64Array(nValues * nChannels);
  if (nValues === 0) {
    if (data.length) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals has ${data.length} bytes but codes no values`);
    return out;
  }
  const r = new BitReader(data);
  for (let c = 0; c < nChannels; c++) {
    if (r.pos + RICE_K_BITS > r.nbits) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals ends before the Rice parameter of FAP #${c}`);
    const k = r.bits(RICE_K_BITS);
    for (let i = 0; i < nValues; i++) {
      let q = 0;
      for (;;) {
        if (r.pos >= r.nbits) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals ends inside value ${i} of FAP #${c}`);
        if (r.bit()) break;
        q++;
      }
      if (r.pos + k > r.nbits) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals ends inside value ${i} of FAP #${c}`);
      const value = q * 2 ** k + r.bits(k);
      if (value >= 2 ** 32) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals value ${i} of FAP #${c} (${value}) exceeds 32 bits`);
      out[i * nChannels + c] = value;
    }
  }
  const rest = r.nbits - r.pos;
  let nonzero = false;
  while (r.pos < r.nbits) if (r.bit()) nonzero = true;
  if (rest >= 8 || nonzero) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.residuals has ${rest} bits after the last value; expected < 8 zero bits`);
  return out;
}

/** Rice-code frame-major unsigned values (nValues × nChannels); per channel a 5-bit k (bit-count minimum, ties → smallest). */
export function riceEncode(u: ArrayLike<number>, nValues: number, nChannels: number): Uint8Array {
  if (nValues === 0) return new Uint8Array(0);
  const bits: number[] = [];
  const push = (v: number, k: number) => { for (let i = k - 1; i >= 0; i--) bits.push(Math.floor(v / 2 ** i) % 2); };
  for (let c = 0; c < nChannels; c++) {
    let bestK = 0, best = Infinity;
    for (let k = 0; k <= MAX_RICE_K; k++) {
      let total = (k + 1) * nValues;
      for (let i = 0; i < nValues; i++) total += Math.floor(u[i * nChannels + c] / 2 ** k);
      if (total < best) { best = total; bestK = k; }
    }
    push(bestK, RICE_K_BITS);
    for (let i = 0; i < nValues; i++) {
      const v = u[i * nChannels + c];
      const q = Math.floor(v / 2 ** bestK);
      for (let j = 0; j < q; j++) bits.push(0);
      bits.push(1);
      push(v % 2 ** bestK, bestK);
    }
  }
  const out = new Uint8Array(Math.ceil(bits.length / 8));
  bits.forEach((b, i) => { if (b) out[i >>> 3] |= 0x80 >>> (i & 7); });
  return out;
}

/** Quantised frames (frame-major Int32Array, nFrames × nFaps) from one FapFrames; `previous` = last frame before it. */
export function decodeFapFrames(msg: FapFrames, nFaps: number, previous: ArrayLike<number> | null): Int32Array {
  const n = msg.nFrames;
  if (n > MAX_FAP_FRAMES_PER_MESSAGE) throw new WireError(ErrorCode.MESSAGE_TOO_LARGE, `FapFrames.n_frames ${n} exceeds ${MAX_FAP_FRAMES_PER_MESSAGE}`);
  const out = new Int32Array(n * nFaps);
  if (n === 0) {
    if (msg.keyframe.length || msg.residuals.length) throw new WireError(ErrorCode.BAD_MESSAGE, 'FapFrames with n_frames 0 carries values');
    return out;
  }
  const acc = new Float64Array(nFaps);
  let start = 0;
  let deltas: Float64Array;
  if (msg.keyframe.length) {
    if (msg.keyframe.length !== nFaps) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames.keyframe has ${msg.keyframe.length} values, expected ${nFaps} (one per FAP)`);
    for (let f = 0; f < nFaps; f++) acc[f] = msg.keyframe[f];
    deltas = riceDecode(msg.residuals, n - 1, nFaps);
    for (let f = 0; f < nFaps; f++) out[f] = acc[f];
    start = 1;
  } else {
    if (previous === null) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames at frame ${msg.firstFrame} is not a keyframe and there is no previous frame to add its deltas to`);
    if (previous.length !== nFaps) throw new Error(`previous frame has ${previous.length} FAPs, expected ${nFaps}`);
    for (let f = 0; f < nFaps; f++) acc[f] = previous[f];
    deltas = riceDecode(msg.residuals, n, nFaps);
  }
  let maxAbs = 0;
  for (let f = 0; f < nFaps; f++) maxAbs = Math.max(maxAbs, Math.abs(acc[f]));
  for (let i = start, d = 0; i < n; i++, d++) {
    for (let f = 0; f < nFaps; f++) {
      acc[f] += zigzagDecode(deltas[d * nFaps + f]);
      maxAbs = Math.max(maxAbs, Math.abs(acc[f]));
      out[i * nFaps + f] = acc[f];
    }
  }
  if (maxAbs > MAX_QUANTISED) throw new WireError(ErrorCode.BAD_MESSAGE, `FapFrames at frame ${msg.firstFrame} decodes to ${maxAbs} steps, beyond ±${MAX_QUANTISED}`);
  return out;
}

/** Code quantised frames (frame-major, nFrames × nFaps); `previous` null = keyframe. */
export function encodeFapFrames(q: ArrayLike<number>, nFaps: number, firstFrame: bigint, previous: ArrayLike<number> | null): FapFrames {
  const n = q.length / nFaps;
  if (!Number.isInteger(n)) throw new Error(`${q.length} values are not whole frames of ${nFaps} FAPs`);
  const msg = create(FapFramesSchema, { firstFrame, nFrames: n });
  if (n === 0) return msg;
  const deltas: number[] = [];
  if (previous === null) {
    msg.keyframe = Array.from({ length: nFaps }, (_, f) => q[f]);
    for (let i = 1; i < n; i++) for (let f = 0; f < nFaps; f++) deltas.push(zigzagEncode(q[i * nFaps + f] - q[(i - 1) * nFaps + f]));
    msg.residuals = riceEncode(deltas, n - 1, nFaps);
  } else {
    for (let i = 0; i < n; i++) for (let f = 0; f < nFaps; f++) deltas.push(zigzagEncode(q[i * nFaps + f] - (i === 0 ? previous[f] : q[(i - 1) * nFaps + f])));
    msg.residuals = riceEncode(deltas, n, nFaps);
  }
  return msg;
}

/**
 * Per-stream FAP decoder: FapFrames in, FAPU values out; skips messages until a keyframe when it has no state
 * (first message, late join, a gap in first_frame).
 */
export class FapDecoder {
  readonly nFaps: number;
  readonly steps: Float64Array;
  skipped = 0;
  private previous: Int32Array | null = null;
  private expected: bigint | null = null;

  constructor(readonly stream: FapStream) {
    checkFapStream(stream);
    this.nFaps = stream.fapIds.length;
    this.steps = Float64Array.from(stream.quantSteps);
  }

  /** Sample index (at stream.sampleRate) that stream frame `frame` depicts. */
  frameSample(frame: number): number {
    return frame * this.stream.framePeriodSamples;
  }

  /** Returns {firstFrame, values (frame-major FAPU)} or null when skipped or empty. */
  push(msg: FapFrames): { firstFrame: number; values: Float32Array } | null {
    if (msg.nFrames === 0) { decodeFapFrames(msg, this.nFaps, null); return null; }
    if (this.expected !== null && msg.firstFrame !== this.expected) this.previous = null;
    if (msg.keyframe.length === 0 && this.previous === null) { this.skipped++; this.expected = null; return null; }
    const q = decodeFapFrames(msg, this.nFaps, this.previous);
    this.previous = q.slice(q.length - this.nFaps);
    this.expected = msg.firstFrame + BigInt(msg.nFrames);
    const values = new Float32Array(q.length);
    for (let i = 0; i < q.length; i++) values[i] = q[i] * this.steps[i % this.nFaps];
    return { firstFrame: Number(msg.firstFrame), values };
  }
}
