// Mirror page: the face, and (with ?demo=1) a demo FAP trajectory; ?faps=51:100,52:-300 holds a fixed pose.
import { FaceRenderer } from '../face/renderer';
import { PAPER_FAPS } from '../face/faps';

const canvas = document.getElementById('face') as HTMLCanvasElement;
const face = new FaceRenderer(canvas, { maxPixelRatio: 2 });
const params = new URLSearchParams(location.search);

const fixed = params.get('faps');
if (fixed) {
  const pairs = fixed.split(',').map((s) => s.split(':').map(Number));
  face.bindFaps(pairs.map((p) => p[0]));
  face.setFaps(pairs.map((p) => p[1]));
} else {
  face.bindFaps(PAPER_FAPS);
}
const demo = params.get('demo') === '1';
const values = new Float32Array(PAPER_FAPS.length);
addEventListener('resize', () => face.resize());

function frame(nowMs: number) {
  if (demo && !fixed) {
    const t = nowMs / 1000;
    const open = Math.max(0, Math.sin(2 * Math.PI * 2.1 * t)) * (0.6 + 0.4 * Math.sin(2 * Math.PI * 0.37 * t));
    values[0] = 60 * open; // 51: upper lip down (positive) a little
    values[1] = -420 * open; // 52: lower lip down (negative up)
    values[2] = 40 * Math.sin(2 * Math.PI * 0.5 * t); // 59, 60: corners
    values[3] = 40 * Math.sin(2 * Math.PI * 0.5 * t);
    face.setFaps(values);
  }
  face.render();
  requestAnimationFrame(frame);
}
requestAnimationFrame(frame);
(window as unknown as { __mouthpiece: unknown }).__mouthpiece = { face, ready: true };
