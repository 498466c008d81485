// Opus in the client without a browser: the RFC 6716 packet parser on hand-made layouts (the golden vectors in
// codec.test.ts check it against libopus), the 20 ms framing of the uplink, the encoder configuration.
import { describe, expect, it } from 'vitest';
import { FrameAccumulator, frameSamples, opusDelaySamples, opusEncoderConfig } from '../src/audio/opusCodec';
import { opusFrameSize48k, opusHasLbrr, opusSamplesAt, parseOpusPacket, type OpusPacketInfo } from '../src/net/opus';

const info = (p: number[]): OpusPacketInfo => {
  const r = parseOpusPacket(new Uint8Array(p));
  if (typeof r === 'string') throw new Error(r);
  return r;
};
const reason = (p: number[]): string => {
  const r = parseOpusPacket(new Uint8Array(p));
  return typeof r === 'string' ? r : 'valid';
};

describe('Opus packet layout (RFC 6716 §3.1-3.2)', () => {
  it('reads the frame size from every TOC configuration', () => {
    // SILK NB/MB/WB 10/20/40/60 ms, hybrid 10/20 ms, CELT 2.5/5/10/20 ms
    expect([0, 1, 2, 3].map((c) => opusFrameSize48k(c << 3))).toEqual([480, 960, 1920, 2880]);
    expect([12, 13].map((c) => opusFrameSize48k(c << 3))).toEqual([480, 960]);
    expect([16, 17, 18, 19].map((c) => opusFrameSize48k(c << 3))).toEqual([120, 240, 480, 960]);
  });
  it('parses codes 0-3 with their frame sizes', () => {
    expect(info([0x48, 1, 2, 3])).toMatchObject({ frames: 1, samples48k: 960, frameSizes: [3], frameOffsets: [1] });
    expect(info([0x49, 1, 2, 3, 4])).toMatchObject({ frames: 2, samples48k: 1920, frameSizes: [2, 2] });
    expect(info([0x4a, 1, 9, 8, 7])).toMatchObject({ frames: 2, frameSizes: [1, 2], frameOffsets: [2, 3] });
    // code 3 CBR 3 frames of 2 bytes; VBR with 2 bytes of padding
    expect(info([0x4b, 0x03, 1, 1, 2, 2, 3, 3])).toMatchObject({ frames: 3, samples48k: 2880, frameSizes: [2, 2, 2] });
    expect(info([0x4b, 0xc2, 2, 1, 7, 8, 8, 0, 0])).toMatchObject({ frames: 2, frameSizes: [1, 2], frameOffsets: [4, 5] });
    expect(opusSamplesAt(info([0x48, 0]), 16000)).toBe(320);
    expect(info([0x4c, 0]).stereo).toBe(true);
  });
  it('refuses what libopus refuses', () => {
    expect(reason([])).toBe('empty');
    expect(reason([0x49, 1, 2, 3])).toMatch(/odd payload/);
    expect(reason([0x4a, 250, 0])).toMatch(/first frame is longer/);
    expect(reason([0x4b])).toMatch(/without a frame count/);
    expect(reason([0x4b, 0x00])).toMatch(/0 frames/);
    expect(reason([0x4b, 0x07, ...new Array(70).fill(0)])).toMatch(/7 frames of 20 ms/);
    expect(reason([0x4b, 0x03, 1, 2, 3, 4])).toMatch(/do not split/);
    expect(reason([0x4b, 0x42, 200, 1, 2])).toMatch(/padding longer/);
    expect(reason([0x48, ...new Array(1276).fill(1)])).toMatch(/1276 bytes/);
  });
  it('finds the LBRR (FEC) flag after the VAD flags of the first SILK frame', () => {
    expect(opusHasLbrr(info([0x48, 0b0100_0000]), new Uint8Array([0x48, 0b0100_0000]))).toBe(true);
    expect(opusHasLbrr(info([0x48, 0b1000_0000]), new Uint8Array([0x48, 0b1000_0000]))).toBe(false);
    const p60 = [0x58, 0b0001_0000]; // 60 ms: three VAD flags, then LBRR
    expect(opusHasLbrr(info(p60), new Uint8Array(p60))).toBe(true);
    expect(opusHasLbrr(info([0x98, 0xff]), new Uint8Array([0x98, 0xff]))).toBe(false); // CELT: no SILK layer
  });
});

describe('uplink framing', () => {
  it('hands out whole 20 ms frames whatever the block sizes, and counts them', () => {
    const acc = new FrameAccumulator(frameSamples(16000));
    const got: Array<[number, number, number]> = [];
    let t = 0;
    for (const n of [128, 128, 100, 500, 7, 1000]) {
      const block = Float32Array.from({ length: n }, () => t++);
      acc.push(block, n, (frame, first) => got.push([first, frame[0], frame[319]]));
    }
    expect(got).toEqual([[0, 0, 319], [320, 320, 639], [640, 640, 959], [960, 960, 1279], [1280, 1280, 1599]]);
    expect(acc.emitted).toBe(1600);
    acc.reset();
    acc.push(new Float32Array(320), 320, (_f, first) => expect(first).toBe(0));
  });
  it('asks WebCodecs for mono CBR 20 ms packets; FEC only where SILK carries it', () => {
    const celt = opusEncoderConfig(16000, 24000, 'lowdelay') as AudioEncoderConfig & { opus: Record<string, unknown> };
    expect(celt).toMatchObject({ codec: 'opus', sampleRate: 16000, numberOfChannels: 1, bitrate: 24000, bitrateMode: 'constant' });
    expect(celt.opus).toMatchObject({ frameDuration: 20000, application: 'lowdelay' });
    expect(celt.opus.useinbandfec).toBeUndefined();
    const silk = opusEncoderConfig(16000, 24000, 'voip') as AudioEncoderConfig & { opus: Record<string, unknown> };
    expect(silk.opus).toMatchObject({ useinbandfec: true, packetlossperc: 10 });
    expect([opusDelaySamples(16000, 'lowdelay'), opusDelaySamples(16000, 'voip'), opusDelaySamples(48000, 'voip')]).toEqual([40, 104, 312]);
  });
});
