// The wire codec against the golden vectors in proto/vectors (written by the server side's make_vectors.py).
import { readFileSync } from 'node:fs';
import { join } from 'node:path';
import { describe, expect, it } from 'vitest';
import { fromJson, toJson, type JsonValue } from '@bufbuild/protobuf';
import {
  ClientMessageSchema, FapStreamSchema, ServerMessageSchema,
} from '../src/net/gen/mouthpiece/v1/stream_pb';
import {
  decodeClientMessage, decodeFapFrames, decodeServerMessage, encodeClientMessage, encodeFapFrames,
  encodeServerMessage, ErrorCode, FapDecoder, MAX_MESSAGE_BYTES, riceDecode, riceEncode, WireError,
  SampleEncoding, zigzagDecode, zigzagEncode, type FapFrames,
} from '../src/net/codec';
import { opusHasLbrr, opusSamplesAt, parseOpusPacket } from '../src/net/opus';
import { unpackPcm16 } from '../src/audio/pcm';

const dir = join(import.meta.dirname, '..', '..', 'proto', 'vectors');
interface FapMeta { stream: JsonValue; previous: number[] | null; quantised?: number[][]; values?: number[][] }
interface OpusMeta { toc: number; samples_48k: number; samples_16k: number; frames: number; lbrr: boolean }
interface Vector { name: string; file: string; envelope: 'ClientMessage' | 'ServerMessage'; case: string; json: JsonValue; faps?: FapMeta; pcm16?: number[]; opus?: OpusMeta }
interface Invalid { name: string; file: string; envelope: string; error: string; reason: string; faps?: FapMeta; audio?: { encoding: string; sample_rate: number } }
const meta = JSON.parse(readFileSync(join(dir, 'vectors.json'), 'utf8')) as { limits: Record<string, number>; vectors: Vector[]; invalid: Invalid[] };
const camel = (s: string) => s.replace(/_([a-z])/g, (_m, c: string) => c.toUpperCase());
const bytes = (f: string) => new Uint8Array(readFileSync(join(dir, f)));

function fapFramesOf(msg: ReturnType<typeof decodeServerMessage>): FapFrames | undefined {
  const m = msg.message;
  if (m.case === 'faps') return m.value;
  if (m.case === 'participantFaps') return m.value.faps;
  return undefined;
}

function checkOpus(packet: Uint8Array, want: OpusMeta): void {
  const info = parseOpusPacket(packet);
  if (typeof info === 'string') throw new Error(info);
  expect(info.toc).toBe(want.toc);
  expect(info.samples48k).toBe(want.samples_48k);
  expect(opusSamplesAt(info, 16000)).toBe(want.samples_16k);
  expect(info.frames).toBe(want.frames);
  expect(opusHasLbrr(info, packet)).toBe(want.lbrr);
}

describe('golden vectors', () => {
  it('agree with our limits', () => {
    expect(meta.limits.max_message_bytes).toBe(MAX_MESSAGE_BYTES);
    expect(meta.vectors.length).toBeGreaterThan(20);
  });

  it.each(meta.vectors.map((v) => [v.name, v] as const))('%s decodes to its meaning and re-encodes byte-identically', (_name, v) => {
    const data = bytes(v.file);
    if (v.envelope === 'ClientMessage') {
      const msg = decodeClientMessage(data, v.opus ? { encoding: SampleEncoding.OPUS, sampleRate: 16000 } : undefined);
      if (v.opus && msg.message.case === 'audio') checkOpus(msg.message.value.samples, v.opus);
      expect(msg.message.case).toBe(camel(v.case));
      expect(toJson(ClientMessageSchema, msg)).toEqual(v.json);
      expect(encodeClientMessage(msg)).toEqual(data);
      expect(encodeClientMessage(fromJson(ClientMessageSchema, v.json))).toEqual(data);
      if (v.pcm16 && msg.message.case === 'audio') expect(Array.from(unpackPcm16(msg.message.value.samples))).toEqual(v.pcm16);
    } else {
      const msg = decodeServerMessage(data);
      expect(msg.message.case).toBe(camel(v.case));
      expect(toJson(ServerMessageSchema, msg)).toEqual(v.json);
      expect(encodeServerMessage(msg)).toEqual(data);
      expect(encodeServerMessage(fromJson(ServerMessageSchema, v.json))).toEqual(data);
      if (v.opus && msg.message.case === 'participantAudio') checkOpus(msg.message.value.audio!.samples, v.opus);
      if (v.pcm16 && msg.message.case === 'participantAudio') expect(Array.from(unpackPcm16(msg.message.value.audio!.samples))).toEqual(v.pcm16);
      if (v.faps) {
        const frames = fapFramesOf(msg)!;
        const stream = fromJson(FapStreamSchema, v.faps.stream);
        const nFaps = stream.fapIds.length;
        const q = decodeFapFrames(frames, nFaps, v.faps.previous);
        expect(Array.from(q)).toEqual(v.faps.quantised!.flat());
        // de-quantisation: value = q * step, exactly as the vector's meaning
        const values = Array.from(q, (x, i) => x * stream.quantSteps[i % nFaps]);
        expect(values).toEqual(v.faps.values!.flat());
        // our encoder writes the same payload (canonical Rice parameter, same padding)
        const again = encodeFapFrames(q, nFaps, frames.firstFrame, v.faps.previous);
        expect(again.keyframe).toEqual(frames.keyframe);
        expect(again.residuals).toEqual(frames.residuals);
        expect(again.nFrames).toBe(frames.nFrames);
      }
    }
  });

  it.each(meta.invalid.map((v) => [v.name, v] as const))('%s is refused with its error code', (_name, v) => {
    const data = bytes(v.file);
    const expected = ErrorCode[v.error as keyof typeof ErrorCode];
    const run = () => {
      if (v.envelope === 'ClientMessage') {
        const audio = v.audio ? { encoding: SampleEncoding[v.audio.encoding.replace('SAMPLE_ENCODING_', '') as keyof typeof SampleEncoding], sampleRate: v.audio.sample_rate } : undefined;
        return decodeClientMessage(data, audio);
      }
      const msg = decodeServerMessage(data);
      if (v.faps) {
        const stream = fromJson(FapStreamSchema, v.faps.stream);
        decodeFapFrames(fapFramesOf(msg)!, stream.fapIds.length, v.faps.previous);
      }
      return msg;
    };
    let err: unknown;
    try { run(); } catch (e) { err = e; }
    expect(err, `${v.name} (${v.reason}) was accepted`).toBeInstanceOf(WireError);
    expect((err as WireError).code).toBe(expected);
    expect((err as WireError).closeCode).toBe(4000 + expected);
  });
});

describe('FAP coding', () => {
  it('zigzag maps 0,-1,1,-2 to 0,1,2,3 and back', () => {
    expect([0, -1, 1, -2, 2].map(zigzagEncode)).toEqual([0, 1, 2, 3, 4]);
    for (const d of [0, 5, -5, 2 ** 30, -(2 ** 31)]) expect(zigzagDecode(zigzagEncode(d))).toBe(d);
  });
  it('Rice coding round-trips random values', () => {
    let seed = 1;
    const rand = () => ((seed = (seed * 1103515245 + 12345) % 2 ** 31) / 2 ** 31);
    for (let trial = 0; trial < 20; trial++) {
      const n = 1 + Math.floor(rand() * 30), c = 1 + Math.floor(rand() * 6);
      const u = Array.from({ length: n * c }, () => Math.floor(rand() ** 4 * 5000));
      expect(Array.from(riceDecode(riceEncode(u, n, c), n, c))).toEqual(u);
    }
  });
  it('FapDecoder follows a stream, skips until a keyframe after a gap', () => {
    const v = meta.vectors;
    const key = decodeServerMessage(bytes(v.find((x) => x.name === 'server_faps_keyframe')!.file));
    const delta = decodeServerMessage(bytes(v.find((x) => x.name === 'server_faps_delta')!.file));
    const ready = decodeServerMessage(bytes(v.find((x) => x.name === 'server_ready')!.file));
    if (ready.message.case !== 'ready') throw new Error('not ready');
    const dec = new FapDecoder(ready.message.value.faps!);
    expect(dec.push(fapFramesOf(delta)!)).toBeNull(); // no state yet
    expect(dec.skipped).toBe(1);
    const a = dec.push(fapFramesOf(key)!)!;
    expect(a.firstFrame).toBe(0);
    expect(Array.from(a.values.slice(0, 8))).toEqual([0, 0, 32, 32, -16, -72, 32, 24]);
    const b = dec.push(fapFramesOf(delta)!)!;
    expect(b.firstFrame).toBe(5);
    expect(dec.frameSample(b.firstFrame)).toBe(5 * 640);
    const want = v.find((x) => x.name === 'server_faps_delta')!.faps!.values!.flat();
    expect(Array.from(b.values)).toEqual(want);
  });
});

describe('sync fields of relayed participants', () => {
  it('ParticipantAudio.firstSample is an exact bigint (0 in vectors made before the field)', () => {
    const m = decodeServerMessage(bytes('server_participant_audio_first_sample.bin')).message;
    expect(m.case === 'participantAudio' && m.value.firstSample).toBe((1n << 33n) + 6880n);
    const old = decodeServerMessage(bytes('server_participant_audio.bin')).message;
    expect(old.case === 'participantAudio' && [old.value.firstSample, old.value.audio?.sequence]).toEqual([0n, 42]);
  });

  it('Participant.algorithmicLatencySamples in RoomState and Presence', () => {
    const m = decodeServerMessage(bytes('server_room_state_latency.bin')).message;
    expect(m.case === 'roomState' && m.value.participants.map((p) => p.algorithmicLatencySamples)).toEqual([1600, 2720]);
    const j = decodeServerMessage(bytes('server_presence_joined_latency.bin')).message;
    expect(j.case === 'presence' && j.value.participant?.algorithmicLatencySamples).toBe(2720);
  });
});
