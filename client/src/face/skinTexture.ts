// Procedural skin texture in the canonical mesh's UV layout (v grows downwards, like an image): base skin, cheek
// warmth, lips, brows, lash lines, nostril shadow.  Drawn on a canvas once at start-up; nothing downloaded.
import { LOWER_OUTER_LIP, UPPER_OUTER_LIP } from './landmarks';

const RIGHT_BROW = [70, 63, 105, 66, 107, 55, 65, 52, 53, 46];
const LEFT_BROW = [300, 293, 334, 296, 336, 285, 295, 282, 283, 276];
const RIGHT_UPPER_LID = [33, 246, 161, 160, 159, 158, 157, 173, 133];
const LEFT_UPPER_LID = [263, 466, 388, 387, 386, 385, 384, 398, 362];

export const SKIN_BASE = '#d8a68c';

export function drawSkinTexture(uvs: ArrayLike<number>, size = 1024): HTMLCanvasElement {
  const canvas = document.createElement('canvas');
  canvas.width = size; canvas.height = size;
  const ctx = canvas.getContext('2d');
  if (!ctx) throw new Error('2D canvas unavailable');
  const P = (i: number): [number, number] => [uvs[2 * i] * size, uvs[2 * i + 1] * size];
  const path = (ids: readonly number[], close: boolean) => {
    ctx.beginPath();
    ids.forEach((id, k) => { const [x, y] = P(id); if (k === 0) ctx.moveTo(x, y); else ctx.lineTo(x, y); });
    if (close) ctx.closePath();
  };
  ctx.fillStyle = SKIN_BASE;
  ctx.fillRect(0, 0, size, size);

  // gentle mottling so the skin is not plastic-flat
  const rand = mulberry32(7);
  ctx.globalAlpha = 0.035;
  for (let k = 0; k < 2500; k++) {
    ctx.fillStyle = rand() < 0.5 ? '#b07a66' : '#f0c8b4';
    ctx.beginPath();
    ctx.arc(rand() * size, rand() * size, 2 + rand() * 10, 0, 2 * Math.PI);
    ctx.fill();
  }
  ctx.globalAlpha = 1;

  const glow = (id: number, r: number, color: string, alpha: number) => {
    const [x, y] = P(id);
    const g = ctx.createRadialGradient(x, y, 0, x, y, r * size);
    g.addColorStop(0, color); g.addColorStop(1, 'rgba(0,0,0,0)');
    ctx.globalAlpha = alpha; ctx.fillStyle = g;
    ctx.fillRect(x - r * size, y - r * size, 2 * r * size, 2 * r * size);
    ctx.globalAlpha = 1;
  };
  glow(205, 0.11, '#d2786e', 0.35); // cheeks
  glow(425, 0.11, '#d2786e', 0.35);
  glow(4, 0.05, '#d68a7c', 0.25); // nose tip
  glow(152, 0.08, '#c99080', 0.2); // chin
  glow(159, 0.05, '#9c6e68', 0.25); // upper lids, slightly darker
  glow(386, 0.05, '#9c6e68', 0.25);

  // lips
  ctx.filter = 'blur(3px)';
  path([...UPPER_OUTER_LIP, ...[...LOWER_OUTER_LIP].reverse()], true);
  ctx.fillStyle = '#b8675f';
  ctx.fill();
  ctx.filter = 'blur(1px)';
  ctx.strokeStyle = '#8e4a45';
  ctx.lineWidth = size * 0.004;
  path([78, 191, 80, 81, 82, 13, 312, 311, 310, 415, 308], false); // lip line (inner contour)
  ctx.stroke();

  // brows: a filled band between the upper and lower brow rows, then fine hair strokes
  for (const brow of [RIGHT_BROW, LEFT_BROW]) {
    ctx.filter = 'blur(4px)';
    path(brow, true);
    ctx.fillStyle = 'rgba(70,45,32,0.85)';
    ctx.fill();
    ctx.filter = 'none';
    ctx.strokeStyle = 'rgba(50,32,24,0.5)';
    ctx.lineWidth = 1.5;
    const upper = brow.slice(0, 5), lower = brow.slice(5).reverse();
    for (let k = 0; k < 160; k++) {
      const s = rand() * 4, i0 = Math.floor(s), f = s - i0;
      const [ax, ay] = P(upper[i0]), [bx, by] = P(upper[i0 + 1]);
      const [cx, cy] = P(lower[i0]), [dx, dy] = P(lower[i0 + 1]);
      const ux = ax + (bx - ax) * f, uy = ay + (by - ay) * f, lx = cx + (dx - cx) * f, ly = cy + (dy - cy) * f;
      const h = rand();
      const x0 = lx + (ux - lx) * h * 0.6, y0 = ly + (uy - ly) * h * 0.6;
      ctx.beginPath(); ctx.moveTo(x0, y0); ctx.lineTo(x0 + (ux - lx) * 0.5 + 4, y0 + (uy - ly) * 0.5); ctx.stroke();
    }
  }

  // lash lines along the upper lids
  ctx.filter = 'blur(1.5px)';
  ctx.strokeStyle = 'rgba(35,22,18,0.95)';
  ctx.lineWidth = size * 0.006;
  for (const lid of [RIGHT_UPPER_LID, LEFT_UPPER_LID]) { path(lid, false); ctx.stroke(); }

  // nostril shadow
  ctx.filter = 'blur(3px)';
  for (const id of [79, 309]) {
    const [x, y] = P(id);
    ctx.fillStyle = 'rgba(90,45,40,0.75)';
    ctx.beginPath(); ctx.ellipse(x, y, size * 0.012, size * 0.006, 0, 0, 2 * Math.PI); ctx.fill();
  }
  ctx.filter = 'none';
  return canvas;
}

function mulberry32(seed: number): () => number {
  let a = seed >>> 0;
  return () => {
    a = (a + 0x6d2b79f5) >>> 0;
    let t = a;
    t = Math.imul(t ^ (t >>> 15), t | 1);
    t ^= t + Math.imul(t ^ (t >>> 7), t | 61);
    return ((t ^ (t >>> 14)) >>> 0) / 4294967296;
  };
}
