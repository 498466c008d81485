// The avatar: face mesh (deformed by FAPs) + head shell + eyeballs + mouth interior, lit with three lights.
// The per-frame path (setFaps + render) allocates nothing: positions/normals are written into the geometry's
// own typed arrays.
import * as THREE from 'three';
import { loadCanonicalFace } from './canonical';
import { FapDeformer, type BoundFaps } from './deform';
import { eyeSocket, eyeballArrays } from './eyes';
import { boundaryLoop, buildHeadShell, defaultShellOptions } from './headShell';
import { LEFT_EYE_CONTOUR, LOWER_OUTER_LIP, RIGHT_EYE_CONTOUR, UPPER_OUTER_LIP, landmarkOf } from './landmarks';
import type { FaceMesh } from './mesh';
import { computeNormals } from './normals';
import { drawSkinTexture } from './skinTexture';

export interface FaceRendererOptions {
  /** Device pixel ratio cap (SwiftShader / weak GPUs). */
  maxPixelRatio?: number;
  background?: number | null;
  /** Camera yaw around the head (radians; 0 = frontal). */
  yaw?: number;
}

export class FaceRenderer {
  readonly deformer: FapDeformer;
  readonly mesh: FaceMesh;
  private readonly renderer: THREE.WebGLRenderer;
  private readonly scene = new THREE.Scene();
  private readonly camera: THREE.PerspectiveCamera;
  private readonly geometry = new THREE.BufferGeometry();
  private readonly positions: Float32Array; // face + shell, live
  private readonly normals: Float32Array;
  private readonly allIndices: Uint32Array;
  private readonly faceView: Float32Array; // the face part of `positions`
  private readonly lowerTeeth: THREE.Object3D;
  private readonly lowerTeethRest: THREE.Vector3;
  private readonly innerLowerLip: number;
  private bound: BoundFaps;
  private dirty = true;
  private readonly shown = new Float32Array(68);

  constructor(readonly canvas: HTMLCanvasElement, opts: FaceRendererOptions = {}) {
    this.mesh = loadCanonicalFace();
    this.deformer = new FapDeformer(this.mesh);
    this.bound = this.deformer.bind([]);
    this.innerLowerLip = landmarkOf('2.3');

    const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, alpha: opts.background === null, preserveDrawingBuffer: true });
    renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, opts.maxPixelRatio ?? 2));
    renderer.outputColorSpace = THREE.SRGBColorSpace;
    renderer.toneMapping = THREE.ACESFilmicToneMapping;
    renderer.toneMappingExposure = 1.05;
    this.renderer = renderer;
    if (opts.background !== null) this.scene.background = new THREE.Color(opts.background ?? 0x1d2430);

    // --- face + head shell in one geometry, so normals are smooth across the seam
    const face = this.mesh;
    const loop = boundaryLoop(face.indices);
    const shell = buildHeadShell(face.positions, loop, defaultShellOptions(face.positions));
    const nFace = face.vertexCount, nAll = nFace + shell.vertexCount;
    this.positions = new Float32Array(3 * nAll);
    this.positions.set(face.positions);
    this.positions.set(shell.positions, 3 * nFace);
    this.faceView = this.positions.subarray(0, 3 * nFace);
    this.normals = new Float32Array(3 * nAll);
    this.allIndices = new Uint32Array(face.indices.length + shell.indices.length);
    this.allIndices.set(face.indices);
    this.allIndices.set(shell.indices, face.indices.length);
    const uvs = new Float32Array(2 * nAll);
    uvs.set(face.uvs);
    for (let i = nFace; i < nAll; i++) { uvs[2 * i] = 0.02; uvs[2 * i + 1] = 0.02; } // plain skin corner of the texture
    const colors = new Float32Array(3 * nAll).fill(1);
    const hairRgb = [0.16, 0.11, 0.085];
    for (let k = 0; k < shell.vertexCount; k++) {
      const h = shell.hair[k], o = 3 * (nFace + k);
      if (h >= 0) for (let c = 0; c < 3; c++) colors[o + c] = 1 + (hairRgb[c] - 1) * h;
      else for (let c = 0; c < 3; c++) colors[o + c] = 1 + 0.55 * h; // the neck fades into the background
    }
    computeNormals(this.positions, this.allIndices, this.normals);
    this.geometry.setAttribute('position', new THREE.BufferAttribute(this.positions, 3).setUsage(THREE.DynamicDrawUsage));
    this.geometry.setAttribute('normal', new THREE.BufferAttribute(this.normals, 3).setUsage(THREE.DynamicDrawUsage));
    this.geometry.setAttribute('uv', new THREE.BufferAttribute(uvs, 2));
    this.geometry.setAttribute('color', new THREE.BufferAttribute(colors, 3));
    this.geometry.setIndex(new THREE.BufferAttribute(this.allIndices, 1));
    this.geometry.computeBoundingSphere();

    const skinMap = new THREE.CanvasTexture(drawSkinTexture(face.uvs));
    skinMap.flipY = false;
    skinMap.colorSpace = THREE.SRGBColorSpace;
    skinMap.anisotropy = 4;
    const skin = new THREE.MeshPhysicalMaterial({
      map: skinMap, vertexColors: true, roughness: 0.62, metalness: 0,
      sheen: 0.35, sheenRoughness: 0.6, sheenColor: new THREE.Color(0xff9a88),
      clearcoat: 0.06, clearcoatRoughness: 0.5, side: THREE.FrontSide,
    });
    const head = new THREE.Mesh(this.geometry, skin);
    this.scene.add(head);

    // --- eyes
    for (const contour of [RIGHT_EYE_CONTOUR, LEFT_EYE_CONTOUR]) {
      const socket = eyeSocket(face.positions, contour);
      const arr = eyeballArrays(socket.radius);
      const g = new THREE.BufferGeometry();
      g.setAttribute('position', new THREE.BufferAttribute(arr.positions, 3));
      g.setAttribute('normal', new THREE.BufferAttribute(arr.normals, 3));
      g.setAttribute('color', new THREE.BufferAttribute(arr.colors, 3));
      g.setIndex(new THREE.BufferAttribute(arr.indices, 1));
      const eye = new THREE.Mesh(g, new THREE.MeshPhysicalMaterial({ vertexColors: true, roughness: 0.25, clearcoat: 1, clearcoatRoughness: 0.03 }));
      eye.position.set(...socket.center);
      eye.lookAt(socket.center[0] * 0.15, socket.center[1] - 0.5, 60); // a relaxed gaze at the camera
      this.scene.add(eye);
    }

    // --- mouth interior: dark cavity, teeth, tongue
    const p = face.positions;
    const cornerR = landmarkOf('8.4'), cornerL = landmarkOf('8.3');
    const mouthW = p[3 * cornerL] - p[3 * cornerR];
    const mouthY = (p[3 * landmarkOf('2.2') + 1] + p[3 * landmarkOf('2.3') + 1]) / 2;
    const lipZ = p[3 * landmarkOf('2.2') + 2];
    const cavity = new THREE.Mesh(
      new THREE.SphereGeometry(1, 32, 24),
      new THREE.MeshStandardMaterial({ color: 0x3a1414, roughness: 0.9, side: THREE.BackSide }),
    );
    cavity.scale.set(0.5 * mouthW, 0.55 * mouthW, 0.8 * mouthW);
    cavity.position.set(0, mouthY - 0.1 * mouthW, lipZ - 0.85 * mouthW);
    this.scene.add(cavity);
    const tongue = new THREE.Mesh(new THREE.SphereGeometry(1, 24, 16), new THREE.MeshStandardMaterial({ color: 0x9a4a4a, roughness: 0.55 }));
    tongue.scale.set(0.3 * mouthW, 0.09 * mouthW, 0.45 * mouthW);
    tongue.position.set(0, mouthY - 0.3 * mouthW, lipZ - 0.75 * mouthW);
    this.scene.add(tongue);
    const toothMat = new THREE.MeshPhysicalMaterial({ color: 0xf1ece0, roughness: 0.3, clearcoat: 0.4 });
    const teethRow = (y: number, h: number) => {
      const g = new THREE.CylinderGeometry(0.42 * mouthW, 0.42 * mouthW, h, 40, 1, true, -1.15, 2.3);
      const m = new THREE.Mesh(g, toothMat);
      m.position.set(0, y, lipZ - 0.42 * mouthW - 0.12);
      return m;
    };
    this.scene.add(teethRow(mouthY + 0.13 * mouthW, 0.2 * mouthW));
    this.lowerTeeth = teethRow(mouthY - 0.14 * mouthW, 0.18 * mouthW);
    this.lowerTeethRest = this.lowerTeeth.position.clone();
    this.scene.add(this.lowerTeeth);

    // --- lights: warm key from upper left, cool fill from the right, rim from behind, soft sky/ground ambient
    const key = new THREE.DirectionalLight(0xfff1e0, 2.4);
    key.position.set(-30, 35, 50);
    const fill = new THREE.DirectionalLight(0xdfe8ff, 0.9);
    fill.position.set(40, 5, 35);
    const rim = new THREE.DirectionalLight(0xffffff, 1.6);
    rim.position.set(10, 30, -50);
    this.scene.add(key, fill, rim, new THREE.HemisphereLight(0xf2f0ff, 0x4a3a30, 0.7));

    this.camera = new THREE.PerspectiveCamera(24, 1, 1, 500);
    const yaw = opts.yaw ?? 0;
    this.camera.position.set(62 * Math.sin(yaw), 1.5, 62 * Math.cos(yaw));
    this.camera.lookAt(0, -0.8, 0);
    this.resize();
  }

  /** Bind the stream's FAP ids (order of the values passed to setFaps). */
  bindFaps(ids: readonly number[]): void {
    this.bound = this.deformer.bind(ids);
    this.dirty = true;
  }

  /** Deform the face for one frame of FAP values (in FAPU, order of bindFaps). Allocation-free. */
  setFaps(values: ArrayLike<number>): void {
    let same = !this.dirty && values.length <= this.shown.length;
    for (let i = 0; same && i < values.length; i++) same = this.shown[i] === values[i];
    if (same) return; // nothing moved: keep the mesh (and skip the next render)
    for (let i = 0; i < values.length && i < this.shown.length; i++) this.shown[i] = values[i];
    this.dirty = true;
    this.deformer.apply(this.bound, values, this.faceView);
    computeNormals(this.positions, this.allIndices, this.normals);
    (this.geometry.attributes.position as THREE.BufferAttribute).needsUpdate = true;
    (this.geometry.attributes.normal as THREE.BufferAttribute).needsUpdate = true;
    const dy = this.faceView[3 * this.innerLowerLip + 1] - this.mesh.positions[3 * this.innerLowerLip + 1];
    this.lowerTeeth.position.y = this.lowerTeethRest.y + 0.85 * dy;
  }

  /**
   * The mouth region in drawing-buffer pixels (x right, y down): the projected neutral outer-lip contour, widened
   * by 15 % of the mouth width on each side and extended down by 60 % of it for the opening jaw.
   */
  mouthBox(): { x: number; y: number; width: number; height: number } {
    const p = this.mesh.positions, v = new THREE.Vector3();
    const w = this.canvas.width, h = this.canvas.height;
    let x0 = Infinity, x1 = -Infinity, y0 = Infinity, y1 = -Infinity;
    for (const i of [...UPPER_OUTER_LIP, ...LOWER_OUTER_LIP]) {
      v.set(p[3 * i], p[3 * i + 1], p[3 * i + 2]).project(this.camera);
      const x = ((v.x + 1) / 2) * w, y = ((1 - v.y) / 2) * h;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
    }
    const mw = x1 - x0;
    x0 -= 0.15 * mw; x1 += 0.15 * mw; y0 -= 0.15 * mw; y1 += 0.6 * mw;
    const cx = (a: number, hi: number) => Math.max(0, Math.min(hi, Math.round(a)));
    const X0 = cx(x0, w), X1 = cx(x1, w), Y0 = cx(y0, h), Y1 = cx(y1, h);
    return { x: X0, y: Y0, width: X1 - X0, height: Y1 - Y0 };
  }

  resize(): void {
    const w = this.canvas.clientWidth || this.canvas.width, h = this.canvas.clientHeight || this.canvas.height;
    this.renderer.setSize(w, h, false);
    this.camera.aspect = w / h;
    this.camera.updateProjectionMatrix();
    this.dirty = true;
  }

  /** Draw the frame if anything changed since the last draw (`force`: always). The canvas keeps its pixels. */
  render(force = false): void {
    if (!this.dirty && !force) return;
    this.renderer.render(this.scene, this.camera);
    this.dirty = false;
  }

  dispose(): void {
    this.renderer.dispose();
    this.renderer.forceContextLoss(); // free the WebGL context now (browsers cap how many a page may hold)
    this.geometry.dispose();
  }
}
