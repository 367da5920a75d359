// A small WebGL point viewer: points coloured per instance or by their input colours,
// orbit (drag), zoom (wheel), pan (right or shift drag), click to pick a point.
// Input: the display sample of GET /v1/jobs/{id}/points, decoded by decodePoints().

const HEADER_BYTES = 56;
const RECORD_BYTES = 24;

// Decode the binary display sample (layout: model/results/display.py).
export function decodePoints(buffer) {
  const view = new DataView(buffer);
  const magic = String.fromCharCode(...new Uint8Array(buffer, 0, 4));
  if (magic !== "RTXD") throw new Error("not a display sample");
  const count = view.getUint32(8, true);
  const hasRgb = (view.getUint32(12, true) & 1) === 1;
  const totalPoints = Number(view.getBigUint64(16, true));
  const instances = view.getUint32(24, true);
  const sizes = new Uint32Array(buffer.slice(HEADER_BYTES, HEADER_BYTES + 4 * instances));
  const offset = HEADER_BYTES + 4 * instances;
  const records = buffer.slice(offset, offset + RECORD_BYTES * count);
  const floats = new Float32Array(records);
  const ints = new Int32Array(records);
  const labels = new Float32Array(count);
  for (let i = 0; i < count; i++) labels[i] = ints[i * 6 + 3];
  return { count, hasRgb, totalPoints, sizes, records, floats, labels };
}

const VERTEX = `
attribute vec3 position;
attribute vec3 inputColour;
attribute vec3 instanceColour;
attribute float label;
uniform mat4 transform;
uniform float pointSize;
uniform float useInput;
uniform float selected;
varying vec3 colour;
void main() {
  gl_Position = transform * vec4(position, 1.0);
  gl_PointSize = pointSize;
  colour = mix(instanceColour, inputColour, useInput);
  if (selected >= 0.0 && abs(label - selected) < 0.5) colour = mix(colour, vec3(1.0), 0.6);
}`;
const FRAGMENT = `
precision mediump float;
varying vec3 colour;
void main() { gl_FragColor = vec4(colour, 1.0); }`;

function compile(gl, type, source) {
  const shader = gl.createShader(type);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(shader));
  return shader;
}

function multiply(a, b) { // column-major 4x4: a * b
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++)
    for (let r = 0; r < 4; r++) {
      let sum = 0;
      for (let k = 0; k < 4; k++) sum += a[k * 4 + r] * b[c * 4 + k];
      out[c * 4 + r] = sum;
    }
  return out;
}

function perspective(fovy, aspect, near, far) {
  const f = 1 / Math.tan(fovy / 2), nf = 1 / (near - far);
  return new Float32Array([f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) * nf, -1, 0, 0, 2 * far * near * nf, 0]);
}

function lookAt(eye, target, up) {
  const z = normalize(sub(eye, target)), x = normalize(cross(up, z)), y = cross(z, x);
  return new Float32Array([x[0], y[0], z[0], 0, x[1], y[1], z[1], 0, x[2], y[2], z[2], 0,
    -dot(x, eye), -dot(y, eye), -dot(z, eye), 1]);
}
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const normalize = (a) => { const n = Math.hypot(...a) || 1; return [a[0] / n, a[1] / n, a[2] / n]; };

export class PointViewer {
  constructor(canvas, onPick) {
    this.canvas = canvas;
    this.onPick = onPick;
    this.gl = canvas.getContext("webgl", { antialias: false, preserveDrawingBuffer: true });
    if (!this.gl) throw new Error("this browser has no WebGL");
    const gl = this.gl;
    const program = gl.createProgram();
    gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, VERTEX));
    gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, FRAGMENT));
    gl.linkProgram(program);
    if (!gl.getProgramParameter(program, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(program));
    this.program = program;
    this.loc = {};
    for (const name of ["position", "inputColour", "instanceColour", "label"])
      this.loc[name] = gl.getAttribLocation(program, name);
    for (const name of ["transform", "pointSize", "useInput", "selected"])
      this.loc[name] = gl.getUniformLocation(program, name);
    this.records = gl.createBuffer();
    this.labelBuffer = gl.createBuffer();
    this.points = null;
    this.useInput = false;
    this.selected = -1;
    this.resetCamera();
    this.listen();
  }

  setPoints(points) {
    const gl = this.gl;
    this.points = points;
    gl.bindBuffer(gl.ARRAY_BUFFER, this.records);
    gl.bufferData(gl.ARRAY_BUFFER, points.records, gl.STATIC_DRAW);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.labelBuffer);
    gl.bufferData(gl.ARRAY_BUFFER, points.labels, gl.STATIC_DRAW);
    this.selected = -1;
    this.frame(points);
    this.draw();
  }

  // Centre the camera on the points' 2-98 % box.
  frame(points) {
    const f = points.floats, n = points.count, step = Math.max(1, Math.floor(n / 20000));
    const axes = [[], [], []];
    for (let i = 0; i < n; i += step) for (let a = 0; a < 3; a++) axes[a].push(f[i * 6 + a]);
    const lo = [], hi = [];
    for (let a = 0; a < 3; a++) {
      const v = axes[a].sort((p, q) => p - q);
      lo.push(v[Math.floor(0.02 * (v.length - 1))] ?? 0);
      hi.push(v[Math.floor(0.98 * (v.length - 1))] ?? 0);
    }
    this.home = { target: lo.map((l, a) => (l + hi[a]) / 2), radius: Math.max(1e-3, Math.hypot(...sub(hi, lo)) / 2) };
    this.resetCamera();
  }

  resetCamera() {
    const home = this.home || { target: [0, 0, 0], radius: 1 };
    this.target = home.target.slice();
    this.distance = 2.4 * home.radius;
    this.yaw = -0.96;
    this.pitch = 0.6;
  }

  setColourMode(mode) { this.useInput = mode === "input"; this.draw(); }

  eye() {
    const c = Math.cos(this.pitch);
    return [this.target[0] + this.distance * c * Math.cos(this.yaw),
      this.target[1] + this.distance * c * Math.sin(this.yaw),
      this.target[2] + this.distance * Math.sin(this.pitch)];
  }

  transform() {
    const aspect = this.canvas.width / this.canvas.height;
    const radius = this.home ? this.home.radius : 1;
    const near = Math.max(this.distance / 1000, 1e-4), far = this.distance + 20 * radius;
    return multiply(perspective(Math.PI / 4, aspect, near, far), lookAt(this.eye(), this.target, [0, 0, 1]));
  }

  pointSize() {
    if (!this.points) return 2;
    const pixels = this.canvas.width * this.canvas.height;
    return Math.max(1.5, Math.min(5, 1.6 * Math.sqrt(pixels / Math.max(this.points.count, 1))));
  }

  resize() {
    const ratio = window.devicePixelRatio || 1;
    const w = Math.round(this.canvas.clientWidth * ratio), h = Math.round(this.canvas.clientHeight * ratio);
    if (w > 0 && h > 0 && (this.canvas.width !== w || this.canvas.height !== h)) {
      this.canvas.width = w;
      this.canvas.height = h;
    }
  }

  draw() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.render(); });
  }

  render() {
    const gl = this.gl;
    this.resize();
    gl.viewport(0, 0, this.canvas.width, this.canvas.height);
    gl.clearColor(0.08, 0.094, 0.11, 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    if (!this.points) return;
    gl.enable(gl.DEPTH_TEST);
    gl.useProgram(this.program);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.records);
    const attribute = (name, size, type, normalized, offset) => {
      gl.enableVertexAttribArray(this.loc[name]);
      gl.vertexAttribPointer(this.loc[name], size, type, normalized, RECORD_BYTES, offset);
    };
    attribute("position", 3, gl.FLOAT, false, 0);
    attribute("inputColour", 3, gl.UNSIGNED_BYTE, true, 16);
    attribute("instanceColour", 3, gl.UNSIGNED_BYTE, true, 19);
    gl.bindBuffer(gl.ARRAY_BUFFER, this.labelBuffer);
    gl.enableVertexAttribArray(this.loc.label);
    gl.vertexAttribPointer(this.loc.label, 1, gl.FLOAT, false, 4, 0);
    gl.uniformMatrix4fv(this.loc.transform, false, this.transform());
    gl.uniform1f(this.loc.pointSize, this.pointSize());
    gl.uniform1f(this.loc.useInput, this.useInput ? 1 : 0);
    gl.uniform1f(this.loc.selected, this.selected);
    gl.drawArrays(gl.POINTS, 0, this.points.count);
  }

  // Index of the nearest visible point within a few pixels of canvas position (x, y), or -1.
  pick(x, y) {
    if (!this.points) return -1;
    const m = this.transform(), f = this.points.floats, n = this.points.count;
    const w = this.canvas.width, h = this.canvas.height;
    const reach = Math.max(4, this.pointSize());
    let best = -1, bestDepth = Infinity;
    for (let i = 0; i < n; i++) {
      const px = f[i * 6], py = f[i * 6 + 1], pz = f[i * 6 + 2];
      const cw = m[3] * px + m[7] * py + m[11] * pz + m[15];
      if (cw <= 0) continue;
      const sx = ((m[0] * px + m[4] * py + m[8] * pz + m[12]) / cw * 0.5 + 0.5) * w;
      const sy = (0.5 - (m[1] * px + m[5] * py + m[9] * pz + m[13]) / cw * 0.5) * h;
      if (Math.abs(sx - x) > reach || Math.abs(sy - y) > reach) continue;
      if (cw < bestDepth) { bestDepth = cw; best = i; }
    }
    return best;
  }

  listen() {
    const canvas = this.canvas;
    let drag = null;
    canvas.addEventListener("contextmenu", (e) => e.preventDefault());
    canvas.addEventListener("pointerdown", (e) => {
      drag = { x: e.clientX, y: e.clientY, moved: 0, pan: e.button === 2 || e.shiftKey };
      canvas.setPointerCapture(e.pointerId);
    });
    canvas.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY; drag.moved += Math.abs(dx) + Math.abs(dy);
      if (drag.pan) {
        const eye = this.eye(), forward = normalize(sub(this.target, eye));
        const right = normalize(cross(forward, [0, 0, 1])), up = cross(right, forward);
        const scale = this.distance / canvas.clientHeight;
        for (let a = 0; a < 3; a++) this.target[a] += (-dx * right[a] + dy * up[a]) * scale;
      } else {
        this.yaw -= dx * 0.008;
        this.pitch = Math.max(-1.5, Math.min(1.5, this.pitch + dy * 0.008));
      }
      this.draw();
    });
    canvas.addEventListener("pointerup", (e) => {
      if (drag && drag.moved < 4 && e.button === 0) {
        const rect = canvas.getBoundingClientRect();
        const ratio = canvas.width / rect.width;
        const index = this.pick((e.clientX - rect.left) * ratio, (e.clientY - rect.top) * ratio);
        this.selected = index >= 0 ? this.points.labels[index] : -1;
        this.draw();
        if (this.onPick) this.onPick(index);
      }
      drag = null;
    });
    canvas.addEventListener("wheel", (e) => {
      e.preventDefault();
      this.distance *= Math.exp(Math.sign(e.deltaY) * 0.12);
      this.draw();
    }, { passive: false });
    window.addEventListener("resize", () => this.draw());
  }
}
