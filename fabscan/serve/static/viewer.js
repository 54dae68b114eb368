// A point cloud and mesh viewer (three.js, WebGL), turntable frame: mm, z up along the axis.
// Renders on demand (a change of the view or of the data), not in a loop: the scanner's machine has other work.
import * as THREE from "three";
import { OrbitControls } from "three/addons/controls/OrbitControls.js";

export class Viewer {
  constructor(container) {
    this.container = container;
    this.points = 0;      // points shown now
    this.faces = 0;       // mesh faces shown now
    this.updates = 0;     // data updates drawn
    this.object = null;
    this.framed = false;
    this.note = document.createElement("div");
    this.note.className = "note";
    container.appendChild(this.note);
    try {
      this.renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
    } catch (e) {
      this.renderer = null;
      this.note.textContent = "no WebGL in this browser: the points are drawn in 2D (side view)";
      this.canvas2d = document.createElement("canvas");
      container.appendChild(this.canvas2d);
      return;
    }
    this.webgl = true;
    this.renderer.setPixelRatio(1);
    container.appendChild(this.renderer.domElement);
    this.scene = new THREE.Scene();
    this.scene.background = new THREE.Color(0x1b1f24);
    this.camera = new THREE.PerspectiveCamera(35, 1, 1, 5000);
    this.camera.up.set(0, 0, 1);
    this.camera.position.set(0, -420, 260);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.target.set(0, 0, 40);
    this.controls.addEventListener("change", () => this.render());
    const grid = new THREE.PolarGridHelper(100, 8, 5, 64, 0x555555, 0x3a3a3a);
    grid.rotation.x = Math.PI / 2;  // the turntable, in the z = 0 plane
    this.scene.add(grid);
    this.scene.add(new THREE.AmbientLight(0xffffff, 0.55));
    const sun = new THREE.DirectionalLight(0xffffff, 1.6);
    sun.position.set(-200, -300, 400);
    this.scene.add(sun);
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const w = this.container.clientWidth || 640, h = this.container.clientHeight || 480;
    if (this.renderer) {
      this.renderer.setSize(w, h, false);
      this.renderer.domElement.style.width = "100%";
      this.renderer.domElement.style.height = "100%";
      this.camera.aspect = w / h;
      this.camera.updateProjectionMatrix();
      this.render();
    } else if (this.canvas2d) {
      this.canvas2d.width = w; this.canvas2d.height = h;
      this.draw2d();
    }
  }

  render() {
    if (!this.renderer || this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.renderer.render(this.scene, this.camera); });
  }

  _replace(object) {
    if (this.object) {
      this.scene.remove(this.object);
      this.object.geometry.dispose();
      this.object.material.dispose();
    }
    this.object = object;
    if (object) this.scene.add(object);
  }

  _frame(positions) {
    // once per data set: look at what is there (a growing scan keeps the view the user chose)
    if (this.framed || positions.length < 3) return;
    let zmax = 0, rmax = 0;
    for (let i = 0; i < positions.length; i += 3) {
      const r = Math.hypot(positions[i], positions[i + 1]);
      if (r > rmax) rmax = r;
      if (positions[i + 2] > zmax) zmax = positions[i + 2];
    }
    const size = Math.max(rmax, zmax, 30);
    this.controls.target.set(0, 0, zmax / 2);
    this.camera.position.set(0, -3.2 * size, zmax / 2 + 1.6 * size);
    this.controls.update();
    this.framed = true;
  }

  clear() {
    this.points = 0; this.faces = 0; this.framed = false; this.data = null;
    if (this.renderer) { this._replace(null); this.render(); } else this.draw2d();
    this.note.textContent = "";
  }

  setCloud(positions, colours, useColour = true) {
    this.points = positions.length / 3; this.faces = 0; this.updates += 1;
    this.data = { positions, colours };
    if (!this.renderer) { this.draw2d(); return; }
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(positions, 3));
    const coloured = useColour && colours;
    if (coloured) g.setAttribute("color", new THREE.BufferAttribute(colours, 3, true));
    const m = new THREE.PointsMaterial({ size: 1.2, sizeAttenuation: true, vertexColors: !!coloured,
                                         color: coloured ? 0xffffff : 0x90caf9 });
    this._replace(new THREE.Points(g, m));
    this._frame(positions);
    this.note.textContent = `${this.points.toLocaleString()} points`;
    this.render();
  }

  setMesh(vertices, faces, colours, useColour = true) {
    this.points = 0; this.faces = faces.length / 3; this.updates += 1;
    this.data = { positions: vertices, colours };
    if (!this.renderer) { this.draw2d(); return; }
    const g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(vertices, 3));
    g.setIndex(new THREE.BufferAttribute(faces, 1));
    g.computeVertexNormals();
    const coloured = useColour && colours;
    if (coloured) g.setAttribute("color", new THREE.BufferAttribute(colours, 3, true));
    const m = new THREE.MeshStandardMaterial({ vertexColors: !!coloured, color: coloured ? 0xffffff : 0xb0bec5,
                                               roughness: 0.8, metalness: 0.0, side: THREE.DoubleSide });
    this._replace(new THREE.Mesh(g, m));
    this._frame(vertices);
    this.note.textContent = `${this.faces.toLocaleString()} triangles`;
    this.render();
  }

  draw2d() {
    // the fallback without WebGL: x against z (a side view), 1 px a point
    const c = this.canvas2d; if (!c) return;
    const ctx = c.getContext("2d");
    ctx.fillStyle = "#1b1f24"; ctx.fillRect(0, 0, c.width, c.height);
    if (!this.data) return;
    const { positions, colours } = this.data;
    const s = Math.min(c.width, c.height) / 260;
    for (let i = 0, k = 0; i < positions.length; i += 3, k++) {
      ctx.fillStyle = colours ? `rgb(${colours[3 * k]},${colours[3 * k + 1]},${colours[3 * k + 2]})` : "#90caf9";
      ctx.fillRect(c.width / 2 + positions[i] * s, c.height - 20 - positions[i + 2] * s, 1, 1);
    }
  }
}
