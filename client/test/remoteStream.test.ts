import { create } from '@bufbuild/protobuf';
import { describe, expect, it } from 'vitest';
import { encodeFapFrames } from '../src/net/codec';
import { AudioChunkSchema, FapStreamSchema } from '../src/net/gen/mouthpiece/v1/stream_pb';
import { RemoteStream } from '../src/net/remoteStream';

// A stand-in for the page's AudioContext: records what was scheduled when (the logic under test is ours).
function fakeContext() {
  const started: { at: number; n: number }[] = [];
  const ctx = {
    currentTime: 1, sampleRate: 48000, destination: {},
    createGain: () => ({ gain: { value: 1 }, connect() {}, disconnect() {} }),
    createBuffer: (_c: number, n: number) => ({ length: n, getChannelData: () => new Float32Array(n) }),
    createBufferSource: () => {
      const src = { buffer: null as { length: number } | null, connect() {}, start(at: number) { started.push({ at, n: src.buffer!.length }); } };
      return src;
    },
  };
  return { ctx: ctx as unknown as AudioContext, started, raw: ctx };
}
const faps = create(FapStreamSchema, { fapIds: [51, 52], units: [1, 1], quantSteps: [8, 8], sampleRate: 16000, framePeriodSamples: 640, keyframeInterval: 25 });
const chunk = (sequence: number, n = 320) => create(AudioChunkSchema, { sequence, samples: new Uint8Array(2 * n) });

describe('RemoteStream', () => {
  it('from the first chunk: exact timeline, frames keyed by their audio time', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096, 0.06);
    s.onAudio(chunk(0)); s.onAudio(chunk(1));
    expect(started.map((x) => x.at)).toEqual([1 + s.player.scheduler.delay, 1 + s.player.scheduler.delay + 0.02]);
    s.onFaps(encodeFapFrames([1, 2, 3, 4], 2, 0n, null));
    expect(s.frames).toBe(2);
    expect(s.jitter.newestTime).toBeCloseTo(0.04, 9);
    expect(s.player.samples).toBe(640);
  });

  it('a late joiner waits for the first FAP message, then places the next chunk after its frames + latency', () => {
    const { ctx, started } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096, 0.06);
    s.onAudio(chunk(57)); s.onAudio(chunk(58));
    expect(started.length).toBe(0);
    expect(s.waited).toBe(2);
    s.onFaps(encodeFapFrames([0, 0, 8, 8], 2, 30n, null)); // keyframe: frames 30, 31
    expect(s.player.samples).toBe(Math.round(31.5 * 640 + 0.096 * 16000));
    s.onAudio(chunk(59));
    expect(started.length).toBe(1);
  });

  it('skips the time of chunks lost from the sequence while not muted, not while muted', () => {
    const { ctx } = fakeContext();
    const s = new RemoteStream(ctx, faps, 16000, 0.096);
    s.onAudio(chunk(0)); s.onAudio(chunk(3));
    expect(s.lost).toBe(2);
    expect(s.player.samples).toBe(4 * 320);
    s.muted = true;
    s.onAudio(chunk(10));
    expect(s.player.samples).toBe(5 * 320);
  });
});
