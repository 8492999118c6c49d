// The far end of a call: play MPEG-4 FAPs on the CANDIDE-3 face and draw it on a canvas.
// A port of service/fap/player.py (FapPlayer) and the tracker's weak-perspective projection
// (service/core/face.py project_points); the mesh comes from GET /v1/model/candide3 at run
// time (research data, never shipped with the page).
//
//   const player = new FapPlayer(await (await fetch("/v1/model/candide3")).json());
//   const face = new FaceRenderer(canvas, player);
//   face.setTexture(image, points);      // optional: one snapshot of the sender + its points
//   face.draw(frame.faps);               // FAP number -> value (Map or object); held between frames

const AU_RAD = 1e-5;

/** Rotation Rz(rz) Ry(ry) Rx(rx) as a row-major 3x3 array (service/core/candide.py). */
export function rotationMatrix(rx, ry, rz) {
  const cx = Math.cos(rx), sx = Math.sin(rx);
  const cy = Math.cos(ry), sy = Math.sin(ry);
  const cz = Math.cos(rz), sz = Math.sin(rz);
  return [
    cz * cy, cz * sy * sx - sz * cx, cz * sy * cx + sz * sx,
    sz * cy, sz * sy * sx + cz * cx, sz * sy * cx - cz * sx,
    -sy, cy * sx, cy * cx,
  ];
}

const entries = (faps) => (faps instanceof Map ? faps.entries() : Object.entries(faps));

/** Apply FAPs to a neutral CANDIDE-3 face (service/fap/player.py FapPlayer). */
export class FapPlayer {
  /**
   * @param {object} model JSON of GET /v1/model/candide3
   * @param {Float64Array|number[][]} [neutral] neutral vertices (N x 3); default the model's
   */
  constructor(model, neutral) {
    this.model = model;
    const n = model.vertices.length;
    this.n = n;
    this.faces = model.faces;
    this.neutral = new Float64Array(n * 3);
    const src = neutral || model.vertices;
    for (let i = 0; i < n; i++) for (let a = 0; a < 3; a++) this.neutral[3 * i + a] = src[i][a];
    this.featurePoints = model.feature_points;
    this.fapu = this.fapuFromNeutral(this.neutral);
    this.units = new Map();
    this.flipped = [];
    const numbers = Object.keys(model.fap_units).map(Number).sort((a, b) => a - b);
    for (const f of numbers) {
      const unit = model.fap_units[String(f)];
      const info = model.faps[String(f)];
      const dense = new Float64Array(n * 3);
      unit.indices.forEach((v, k) => {
        for (let a = 0; a < 3; a++) dense[3 * v + a] += unit.displacements[k][a];
      });
      const fp = this.featurePoints[info.feature_point];
      if (info.axis >= 0 && fp) {
        let own = 0;
        for (const v of fp) own += dense[3 * v + info.axis];
        own /= fp.length;
        if (own * info.sign < 0) {
          for (let k = 0; k < dense.length; k++) dense[k] = -dense[k];
          this.flipped.push(f);
        }
      }
      const size = this.fapu[info.fapu.toLowerCase()];
      for (let k = 0; k < dense.length; k++) dense[k] *= size;
      this.units.set(f, dense);
    }
  }

  _point(vertices, name) {
    const idx = this.featurePoints[name];
    const p = [0, 0, 0];
    for (const v of idx) for (let a = 0; a < 3; a++) p[a] += vertices[3 * v + a];
    return p.map((x) => x / idx.length);
  }

  /** FAPU of a neutral face (service/fap/fapu.py fapu_from_neutral), model units per unit. */
  fapuFromNeutral(v) {
    const p = (name) => this._point(v, name);
    const irisd = ((p("3.1")[1] - p("3.3")[1]) + (p("3.2")[1] - p("3.4")[1])) / 2;
    const es = Math.abs(p("3.5")[0] - p("3.6")[0]);
    const ens = (p("3.5")[1] + p("3.6")[1]) / 2 - p("9.15")[1];
    const mns = p("9.15")[1] - p("2.2")[1];
    const mw = p("8.3")[0] - p("8.4")[0];
    return { irisd: irisd / 1024, es: es / 1024, ens: ens / 1024, mns: mns / 1024, mw: mw / 1024, au: AU_RAD };
  }

  /** Animated vertices (N*3, model frame, before head rotation); unknown FAPs are ignored. */
  animate(faps) {
    const out = Float64Array.from(this.neutral);
    for (const [key, value] of entries(faps)) {
      const unit = this.units.get(Number(key));
      if (unit === undefined || !value) continue;
      for (let k = 0; k < out.length; k++) out[k] += value * unit[k];
    }
    return out;
  }

  /** Head rotation [rx, ry, rz] in radians from FAPs 48-50 (0 when absent). */
  rotation(faps) {
    const get = (k) => {
      const v = faps instanceof Map ? faps.get(k) : faps[String(k)];
      return v === undefined ? 0 : Number(v);
    };
    return [get(48) * this.fapu.au, get(49) * this.fapu.au, get(50) * this.fapu.au];
  }

  /**
   * Weak-perspective projection: x = s (R v)_x + tx, y = -s (R v)_y + ty; z = (R v)_z.
   * @returns {{xy: Float64Array, z: Float64Array}}
   */
  project(vertices, [rx, ry, rz], tx, ty, s) {
    const r = rotationMatrix(rx, ry, rz);
    const xy = new Float64Array(this.n * 2);
    const z = new Float64Array(this.n);
    for (let i = 0; i < this.n; i++) {
      const x = vertices[3 * i], y = vertices[3 * i + 1], w = vertices[3 * i + 2];
      xy[2 * i] = s * (r[0] * x + r[1] * y + r[2] * w) + tx;
      xy[2 * i + 1] = -s * (r[3] * x + r[4] * y + r[5] * w) + ty;
      z[i] = r[6] * x + r[7] * y + r[8] * w;
    }
    return { xy, z };
  }
}

/** Draw the animated face on a 2D canvas: textured from a snapshot, or shaded. */
export class FaceRenderer {
  constructor(canvas, player, { background = "#181818", skin = [222, 170, 140] } = {}) {
    this.canvas = canvas;
    this.ctx = canvas.getContext("2d");
    this.player = player;
    this.background = background;
    this.skin = skin;
    this.held = new Map(); // FAPs absent from a frame keep their value
    this.texture = null;
    this.nDrawn = 0;
    // winding of each triangle in the frontal neutral view (the mesh is not consistently wound)
    const { xy } = player.project(player.neutral, [0, 0, 0], 0, 0, 1);
    this.frontSign = player.faces.map(([a, b, c]) => Math.sign(area(xy, a, b, c)) || 1);
  }

  /** Texture the face with one frame of the sender and its 113 projected vertices (pixels). */
  setTexture(image, points) {
    this.texture = image ? { image, points } : null;
  }

  /** Forget the held FAPs (a new stream starts). */
  reset() {
    this.held.clear();
  }

  /**
   * Draw one frame.
   * @param {Map<number, number>|object} faps the frame's FAPs (merged into the held values)
   */
  draw(faps) {
    for (const [k, v] of entries(faps)) this.held.set(Number(k), Number(v));
    const { canvas, ctx, player } = this;
    const w = canvas.width, h = canvas.height;
    const verts = player.animate(this.held);
    const rot = player.rotation(this.held);
    const { xy, z } = player.project(verts, rot, w / 2, h * 0.52, 0.4 * h);
    ctx.setTransform(1, 0, 0, 1, 0, 0);
    ctx.fillStyle = this.background;
    ctx.fillRect(0, 0, w, h);
    const r = rotationMatrix(...rot);
    const order = player.faces
      .map((f, k) => [k, z[f[0]] + z[f[1]] + z[f[2]]])
      .sort((a, b) => a[1] - b[1]);
    const tex = this.texture;
    for (const [k] of order) {
      const [a, b, c] = player.faces[k];
      const s = area(xy, a, b, c);
      if (Math.sign(s) !== this.frontSign[k] || Math.abs(s) < 1e-6) continue; // back-facing
      if (tex && this._textured(tex, xy, a, b, c)) continue;
      // shaded: Lambert with a light from the upper front, normal towards the camera
      const n = normal(verts, a, b, c, r);
      const lum = 0.35 + 0.65 * Math.max(0, (n[0] * -0.3 + n[1] * 0.4 + n[2] * 0.87));
      const [cr, cg, cb] = this.skin.map((x) => Math.round(x * lum));
      ctx.fillStyle = `rgb(${cr},${cg},${cb})`;
      ctx.strokeStyle = ctx.fillStyle;
      ctx.lineWidth = 0.6;
      ctx.beginPath();
      ctx.moveTo(xy[2 * a], xy[2 * a + 1]);
      ctx.lineTo(xy[2 * b], xy[2 * b + 1]);
      ctx.lineTo(xy[2 * c], xy[2 * c + 1]);
      ctx.closePath();
      ctx.fill();
      ctx.stroke();
    }
    if (!tex) {
      ctx.strokeStyle = "rgba(40, 20, 10, 0.35)";
      ctx.lineWidth = 0.5;
      ctx.beginPath();
      for (const [k] of order) {
        const [a, b, c] = player.faces[k];
        if (Math.sign(area(xy, a, b, c)) !== this.frontSign[k]) continue;
        ctx.moveTo(xy[2 * a], xy[2 * a + 1]);
        ctx.lineTo(xy[2 * b], xy[2 * b + 1]);
        ctx.lineTo(xy[2 * c], xy[2 * c + 1]);
        ctx.closePath();
      }
      ctx.stroke();
    }
    this.nDrawn += 1;
    this.lastPoints = xy;
    return xy;
  }

  // Affine-map the snapshot's triangle onto the destination triangle; false if degenerate.
  _textured(tex, xy, a, b, c) {
    const p = tex.points;
    const [u0, v0] = p[a], [u1, v1] = p[b], [u2, v2] = p[c];
    const den = (u1 - u0) * (v2 - v0) - (u2 - u0) * (v1 - v0);
    if (Math.abs(den) < 1e-3) return false;
    const x0 = xy[2 * a], y0 = xy[2 * a + 1], x1 = xy[2 * b], y1 = xy[2 * b + 1];
    const x2 = xy[2 * c], y2 = xy[2 * c + 1];
    // matrix M with M (u, v, 1) = (x, y)
    const ma = ((x1 - x0) * (v2 - v0) - (x2 - x0) * (v1 - v0)) / den;
    const mc = ((x2 - x0) * (u1 - u0) - (x1 - x0) * (u2 - u0)) / den;
    const mb = ((y1 - y0) * (v2 - v0) - (y2 - y0) * (v1 - v0)) / den;
    const md = ((y2 - y0) * (u1 - u0) - (y1 - y0) * (u2 - u0)) / den;
    const me = x0 - ma * u0 - mc * v0;
    const mf = y0 - mb * u0 - md * v0;
    const ctx = this.ctx;
    ctx.save();
    // clip to the triangle grown by half a pixel (no seams between neighbours)
    const cx = (x0 + x1 + x2) / 3, cy = (y0 + y1 + y2) / 3;
    const grow = (x, y) => {
      const dx = x - cx, dy = y - cy, d = Math.hypot(dx, dy) || 1;
      return [x + (0.7 * dx) / d, y + (0.7 * dy) / d];
    };
    ctx.beginPath();
    ctx.moveTo(...grow(x0, y0));
    ctx.lineTo(...grow(x1, y1));
    ctx.lineTo(...grow(x2, y2));
    ctx.closePath();
    ctx.clip();
    ctx.setTransform(ma, mb, mc, md, me, mf);
    ctx.drawImage(tex.image, 0, 0);
    ctx.restore();
    return true;
  }
}

function area(xy, a, b, c) {
  return (
    (xy[2 * b] - xy[2 * a]) * (xy[2 * c + 1] - xy[2 * a + 1]) -
    (xy[2 * c] - xy[2 * a]) * (xy[2 * b + 1] - xy[2 * a + 1])
  );
}

function normal(v, a, b, c, r) {
  const e1 = [0, 1, 2].map((k) => v[3 * b + k] - v[3 * a + k]);
  const e2 = [0, 1, 2].map((k) => v[3 * c + k] - v[3 * a + k]);
  let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
  n = [0, 1, 2].map((i) => r[3 * i] * n[0] + r[3 * i + 1] * n[1] + r[3 * i + 2] * n[2]);
  const len = Math.hypot(...n) || 1;
  const s = n[2] < 0 ? -1 : 1; // towards the camera
  return n.map((x) => (s * x) / len);
}
