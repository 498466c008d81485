// One participant's tile in the classroom: their avatar (FaceRenderer + FaceDriver), name, role, and the
// speaking / muted indicators.
import { FaceRenderer } from '../face/renderer';
import { FaceDriver } from '../face/driver';
import { PAPER_FAPS } from '../face/faps';

export class Tile {
  readonly el: HTMLElement;
  readonly canvas: HTMLCanvasElement;
  readonly face: FaceRenderer;
  readonly driver: FaceDriver;
  private readonly nameEl: HTMLElement;
  private readonly roleEl: HTMLElement;

  constructor(parent: HTMLElement, readonly id: string, name: string, role: string, self = false) {
    const el = document.createElement('figure');
    el.className = `tile${self ? ' self' : ''}`;
    el.id = `tile-${id}`;
    el.innerHTML = '<canvas></canvas><figcaption><span class="dot" title="speaking"></span><span class="name"></span>' +
      '<span class="role"></span><span class="muted-badge">muted</span></figcaption>';
    parent.appendChild(el);
    this.el = el;
    this.canvas = el.querySelector('canvas')!;
    this.nameEl = el.querySelector('.name')!;
    this.roleEl = el.querySelector('.role')!;
    this.face = new FaceRenderer(this.canvas, { maxPixelRatio: 1 });
    this.driver = new FaceDriver(this.face, PAPER_FAPS);
    this.update(name, role, false, false);
    this.face.render();
  }

  update(name: string, role: string, muted: boolean, speaking: boolean): void {
    this.nameEl.textContent = name;
    this.roleEl.textContent = role;
    this.el.classList.toggle('teacher', role === 'teacher');
    this.setMuted(muted);
    this.setSpeaking(speaking);
  }

  setMuted(m: boolean): void { this.el.classList.toggle('muted', m); }
  setSpeaking(s: boolean): void { this.el.classList.toggle('speaking', s); }

  resize(): void { this.face.resize(); }

  remove(): void {
    this.face.dispose();
    this.el.remove();
  }
}
