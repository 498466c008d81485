// Drives one avatar from a jitter buffer against an audio playout clock, once per rendered video frame:
// the frame being prepared is shown at the next presentation (≈ now + one frame interval) and stays up for one
// interval, so it depicts the audio audible at the middle of that interval. Allocation-free per frame.
import type { PlayoutClock } from '../audio/playoutClock';
import type { JitterBuffer, SampleState } from '../net/jitterBuffer';
import { AvProbe } from './avProbe';

/** What a driver needs from a renderer (FaceRenderer, or a fake in tests). */
export interface FaceSink {
  bindFaps(ids: readonly number[]): void;
  setFaps(values: ArrayLike<number>): void;
}

export class FaceDriver {
  values: Float32Array;
  readonly probe = new AvProbe();
  /** Smoothed interval between video frames (ms). */
  frameMs = 1000 / 60;
  /** Audio time (s) depicted by the last frame (NaN when nothing was depicted). */
  depicted = NaN;
  /** Audio time (s) the clock said is audible at the last frame's display. */
  audible = NaN;
  state: SampleState = 'empty';
  private lastNow = NaN;

  constructor(readonly face: FaceSink, fapIds: readonly number[]) {
    face.bindFaps(fapIds);
    this.values = new Float32Array(fapIds.length);
  }

  bind(fapIds: readonly number[]): void {
    this.face.bindFaps(fapIds);
    if (this.values.length !== fapIds.length) this.values = new Float32Array(fapIds.length);
  }

  /** Neutral face (no stream). */
  neutral(): void {
    this.values.fill(0);
    this.face.setFaps(this.values);
    this.depicted = NaN;
    this.state = 'empty';
  }

  /**
   * One video frame prepared at performance time `nowMs` (the rAF timestamp). `audibleAtMs(t)`, when given,
   * says when audio time t is audible (independently of the clock's own mapping) and feeds the A/V probe,
   * for audio times in [0, streamEnd].
   */
  step(nowMs: number, jitter: JitterBuffer, clock: PlayoutClock, audibleAtMs?: (t: number) => number, streamEnd = Infinity): SampleState {
    const dt = nowMs - this.lastNow;
    if (dt > 2 && dt < 200) this.frameMs += 0.1 * (dt - this.frameMs);
    this.lastNow = nowMs;
    const centreMs = nowMs + 1.5 * this.frameMs; // shown at the next presentation, for one interval
    const t = clock.nowAt ? clock.nowAt(centreMs) : clock.now();
    if (jitter.nFaps !== this.values.length) this.values = new Float32Array(jitter.nFaps);
    const state = jitter.sample(t, this.values);
    this.state = state;
    this.audible = t;
    this.depicted = state === 'interpolated' ? t : state === 'held' ? jitter.shownTime : NaN;
    this.face.setFaps(this.values);
    if (state === 'held' && t <= streamEnd) this.probe.held++;
    if (t >= 0 && t <= streamEnd) { // the probe measures while the stream has audio for t
      if (!Number.isFinite(this.depicted)) this.probe.blank++;
      else if (audibleAtMs) this.probe.record(centreMs, audibleAtMs(this.depicted));
    }
    return state;
  }
}
