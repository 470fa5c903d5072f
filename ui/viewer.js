// The fused-volume viewer: niivue (vendored UMD bundle, global `niivue`) with
// the CTA in grey, the SPECT-on-CTA as a colour overlay, the epicardial point
// clouds and landmarks as small solids. Artifacts are in LPS mm; niivue's world
// is the NIfTI RAS mm, so points are mapped with (x, y, z) → (−x, −y, z).

const nvlib = globalThis.niivue;

export const OVERLAY_COLORMAPS = ["warm", "hot", "plasma", "viridis", "jet"];

/// LPS ↔ RAS (its own inverse).
export function lpsToRas([x, y, z]) {
  return [-x, -y, z];
}

/// An ascii PLY of `x y z` vertices (what cardiofuse writes) → [[x, y, z], ...].
export function parsePly(text) {
  const end = text.indexOf("end_header");
  if (!text.startsWith("ply") || end < 0) throw new Error("not a PLY file");
  const header = text.slice(0, end);
  if (!/format ascii/.test(header)) throw new Error("only ascii PLY is supported");
  const count = Number((/element vertex (\d+)/.exec(header) || [])[1]);
  const lines = text.slice(end + "end_header".length).trim().split(/\r?\n/);
  const points = [];
  for (let i = 0; i < count && i < lines.length; i++) {
    const [x, y, z] = lines[i].trim().split(/\s+/).map(Number);
    if ([x, y, z].every(Number.isFinite)) points.push([x, y, z]);
  }
  if (points.length !== count) throw new Error(`PLY declares ${count} vertices, ${points.length} read`);
  return points;
}

/// One mesh of an octahedron (radius `r` mm) at every point (LPS), so a point
/// cloud can be drawn by a triangle-mesh renderer in 2-D slices and in 3-D.
export function octahedra(pointsLps, r) {
  const corners = [
    [r, 0, 0], [-r, 0, 0], [0, r, 0], [0, -r, 0], [0, 0, r], [0, 0, -r],
  ];
  const faces = [
    [0, 2, 4], [2, 1, 4], [1, 3, 4], [3, 0, 4], [2, 0, 5], [1, 2, 5], [3, 1, 5], [0, 3, 5],
  ];
  const pts = new Float32Array(pointsLps.length * 18);
  const tris = new Uint32Array(pointsLps.length * 24);
  pointsLps.forEach((p, i) => {
    const [x, y, z] = lpsToRas(p);
    corners.forEach((c, k) => pts.set([x + c[0], y + c[1], z + c[2]], i * 18 + k * 3));
    faces.forEach((f, k) => tris.set(f.map((v) => v + i * 6), i * 24 + k * 3));
  });
  return { pts, tris };
}

export class Viewer {
  constructor(canvas) {
    if (!nvlib) throw new Error("the niivue bundle did not load");
    this.nv = new nvlib.Niivue({
      backColor: [0.07, 0.08, 0.1, 1],
      crosshairColor: [0.2, 1, 0.3, 1],
      show3Dcrosshair: true,
      isColorbar: true,
      dragAndDropEnabled: false,
      meshThicknessOn2D: 3,
      multiplanarShowRender: nvlib.SHOW_RENDER.ALWAYS,
      multiplanarLayout: nvlib.MULTIPLANAR_TYPE.GRID,
      loadingText: "",
      logLevel: "warn",
    });
    this.canvas = canvas;
    this.meshes = {};
    this.onLocation = () => {};
  }

  async attach() {
    await this.nv.attachToCanvas(this.canvas);
    this.nv.setSliceType(this.nv.sliceTypeMultiplanar);
    this.nv.onLocationChange = () => this.onLocation(this.crosshairLps());
  }

  /// Loads the CTA (background) and the SPECT on the CTA grid (overlay).
  async loadVolumes(ctaBuffer, spectBuffer) {
    await this.nv.loadFromArrayBuffer(ctaBuffer, "cta.nii.gz");
    await this.nv.loadFromArrayBuffer(spectBuffer, "spect_on_cta.nii.gz");
    if (this.nv.volumes.length !== 2) throw new Error(`${this.nv.volumes.length} volumes loaded, expected 2`);
    const [cta, spect] = this.nv.volumes;
    cta.colormap = "gray";
    // soft-tissue window: the heart, not the bones, is what is looked at
    cta.cal_min = -200;
    cta.cal_max = 500;
    spect.colormap = "warm";
    spect.opacity = 0.6;
    this.spectMax = spect.robust_max || spect.cal_max;
    this.setThreshold(0.3);
    this.nv.updateGLVolume();
  }

  setOpacity(fraction) {
    this.nv.setOpacity(1, fraction);
  }

  setColormap(name) {
    this.nv.volumes[1].colormap = name;
    this.nv.updateGLVolume();
  }

  /// Shows SPECT voxels above `fraction` of its robust maximum.
  setThreshold(fraction) {
    const spect = this.nv.volumes[1];
    spect.cal_min = fraction * this.spectMax;
    spect.cal_max = this.spectMax;
    this.nv.updateGLVolume();
  }

  /// Adds a point cloud (LPS) as a mesh of small solids in colour `rgba255`.
  addPoints(name, pointsLps, rgba255, radius) {
    const { pts, tris } = octahedra(pointsLps, radius);
    const mesh = new nvlib.NVMesh(pts, tris, name, new Uint8Array(rgba255), 1, true, this.nv.gl);
    this.nv.addMesh(mesh);
    this.meshes[name] = mesh;
    return mesh;
  }

  setMeshVisible(name, visible) {
    const mesh = this.meshes[name];
    if (!mesh) return;
    this.nv.setMeshProperty(mesh.id, "visible", visible);
    this.nv.drawScene();
  }

  /// The crosshair in LPS mm.
  crosshairLps() {
    const mm = this.nv.frac2mm(this.nv.scene.crosshairPos);
    return lpsToRas([mm[0], mm[1], mm[2]]);
  }

  /// Moves the crosshair (every view follows) to an LPS point.
  setCrosshairLps(p) {
    const frac = this.nv.mm2frac(lpsToRas(p));
    this.nv.scene.crosshairPos = frac;
    this.nv.drawScene();
    this.nv.createOnLocationChange();
    this.onLocation(this.crosshairLps());
  }

  /// CSS-pixel position (relative to the canvas) of an LPS point in the 2-D
  /// view `sliceType` (0 axial, 1 coronal, 2 sagittal), or null when not shown.
  pixelOf(p, sliceType) {
    const frac = this.nv.mm2frac(lpsToRas(p));
    const hit = this.nv.frac2canvasPosWithTile(frac, sliceType);
    if (!hit || !hit.pos) return null;
    const ratio = this.nv.uiData.dpr || window.devicePixelRatio || 1;
    return [hit.pos[0] / ratio, hit.pos[1] / ratio];
  }

  /// The SPECT-on-CTA value at an LPS point (for the read-out).
  spectAt(p) {
    const spect = this.nv.volumes[1];
    const vox = spect.mm2vox(lpsToRas(p));
    return spect.getValue(vox[0], vox[1], vox[2]);
  }
}
