// Opus packets on the wire (Hello.encoding = SAMPLE_ENCODING_OPUS: one packet per AudioChunk), read without
// decoding them: the frame layout of RFC 6716 §3.1-3.2 exactly as libopus' opus_packet_parse checks it, the
// duration, and whether the packet carries in-band FEC (LBRR) as libopus' opus_packet_has_lbrr says.
// The server side (server/mouthpiece/wire/opus.py) calls libopus itself; both are checked against proto/vectors.

export interface OpusPacketInfo {
  toc: number;
  /** samples per frame at 48 kHz (120 .. 2880) */
  frameSize48k: number;
  frames: number;
  /** the whole packet's samples at 48 kHz */
  samples48k: number;
  stereo: boolean;
  /** byte offset and length of every frame's data */
  frameOffsets: number[];
  frameSizes: number[];
}

export const MAX_OPUS_PACKET_BYTES = 1275 * 3;

/** Samples per frame at 48 kHz from the TOC byte (RFC 6716 §3.1, Table 2). */
export function opusFrameSize48k(toc: number): number {
  if (toc & 0x80) return 120 << ((toc >> 3) & 3); // CELT-only: 2.5 / 5 / 10 / 20 ms
  if ((toc & 0x60) === 0x60) return (toc & 0x08) ? 960 : 480; // hybrid: 10 / 20 ms
  const size = (toc >> 3) & 3; // SILK-only: 10 / 20 / 40 / 60 ms
  return size === 3 ? 2880 : (48000 << size) / 100;
}

function parseSize(data: Uint8Array, at: number, len: number): [bytes: number, size: number] {
  if (len < 1) return [1, -1];
  if (data[at] < 252) return [1, data[at]];
  if (len < 2) return [1, -1];
  return [2, 4 * data[at + 1] + data[at]];
}

/** The packet's frame layout, or a reason it is not an Opus packet (what libopus calls OPUS_INVALID_PACKET). */
export function parseOpusPacket(packet: Uint8Array): OpusPacketInfo | string {
  if (packet.length === 0) return 'empty';
  const toc = packet[0];
  const frameSize48k = opusFrameSize48k(toc);
  const code = toc & 3;
  let at = 1;
  let len = packet.length - 1;
  let count: number;
  const sizes: number[] = [];
  let lastSize = len;
  if (code === 0) {
    count = 1;
  } else if (code === 1) {
    count = 2;
    if (len & 1) return 'code 1 (two equal frames) with an odd payload length';
    lastSize = len / 2;
    sizes.push(lastSize);
  } else if (code === 2) {
    count = 2;
    const [n, size] = parseSize(packet, at, len);
    len -= n;
    if (size < 0 || size > len) return 'code 2: the first frame is longer than the packet';
    at += n;
    sizes.push(size);
    lastSize = len - size;
  } else {
    if (len < 1) return 'code 3 without a frame count byte';
    const ch = packet[at];
    count = ch & 0x3f;
    if (count <= 0 || frameSize48k * count > 5760) return `code 3 with ${count} frames of ${frameSize48k / 48} ms (at most 120 ms)`;
    at++;
    len--;
    if (ch & 0x40) { // padding
      let p: number;
      do {
        if (len <= 0) return 'code 3: padding runs past the end';
        p = packet[at++];
        len--;
        const tmp = p === 255 ? 254 : p;
        len -= tmp;
      } while (p === 255);
      if (len < 0) return 'code 3: padding longer than the packet';
    }
    if (ch & 0x80) { // VBR
      lastSize = len;
      for (let i = 0; i < count - 1; i++) {
        const [n, size] = parseSize(packet, at, len);
        len -= n;
        if (size < 0 || size > len) return `code 3: frame ${i} is longer than the packet`;
        at += n;
        sizes.push(size);
        lastSize -= n + size;
      }
      if (lastSize < 0) return 'code 3: frame lengths exceed the packet';
    } else { // CBR
      const size = Math.floor(len / count);
      if (size * count !== len) return `code 3 CBR: ${len} bytes do not split into ${count} equal frames`;
      for (let i = 0; i < count - 1; i++) sizes.push(size);
      lastSize = size;
    }
  }
  if (lastSize > 1275) return `a frame of ${lastSize} bytes (at most 1275)`;
  sizes.push(lastSize);
  const frameOffsets: number[] = [];
  for (const size of sizes) { frameOffsets.push(at); at += size; }
  return { toc, frameSize48k, frames: count, samples48k: count * frameSize48k, stereo: (toc & 0x04) !== 0, frameOffsets, frameSizes: sizes };
}

/** libopus' opus_packet_has_lbrr: the packet's first SILK frame carries the FEC copy of the one before it. */
export function opusHasLbrr(info: OpusPacketInfo, packet: Uint8Array): boolean {
  if (info.toc & 0x80) return false; // CELT-only: no SILK layer, no LBRR
  const nbFrames = info.frameSize48k > 960 ? info.frameSize48k / 960 : 1;
  if (info.frameSizes[0] === 0) return false;
  const first = packet[info.frameOffsets[0]];
  let lbrr = (first >> (7 - nbFrames)) & 1;
  if (info.stereo) lbrr = lbrr || ((first >> (6 - 2 * nbFrames)) & 1);
  return lbrr === 1;
}

/** Samples the packet decodes to at `sampleRate` (an Opus rate: 8/12/16/24/48 kHz). */
export function opusSamplesAt(info: OpusPacketInfo, sampleRate: number): number {
  return (info.samples48k * sampleRate) / 48000;
}
