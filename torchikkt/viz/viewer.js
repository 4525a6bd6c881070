// torchikkt viewer: draws a torchikkt.view JSON (see torchikkt/viz/view.py) with MeshCat's
// three.js viewer. Demos are ghosted, plans solid; one time slider moves every track; the
// multipliers of the chosen track are plotted over time with the active steps shaded.
(function () {
  "use strict";
  const data = JSON.parse(document.getElementById("torchikkt-data").textContent);
  const THREE = MeshCat.THREE;
  const viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
  const T = data.T;
  const L = data.links.length;

  function bytes(s) {
    const raw = atob(s);
    const out = new Uint8Array(raw.length);
    for (let i = 0; i < raw.length; i++) out[i] = raw.charCodeAt(i);
    return out.buffer;
  }
  const f32 = (s) => new Float32Array(bytes(s));
  const u32 = (s) => new Uint32Array(bytes(s));
  const hex = (c) => new THREE.Color(c[0], c[1], c[2]);

  function material(color, opacity) {
    const m = new THREE.MeshLambertMaterial({ color: hex(color) });
    if (opacity < 1) {
      m.transparent = true;
      m.opacity = opacity;
      m.depthWrite = false;
    }
    return m;
  }

  function shapeMesh(s, opacity) {
    let geo;
    if (s.kind === "box") geo = new THREE.BoxGeometry(s.size[0], s.size[1], s.size[2]);
    else if (s.kind === "sphere") geo = new THREE.SphereGeometry(s.size[0], 24, 16);
    else if (s.kind === "cylinder") {
      geo = new THREE.CylinderGeometry(s.size[0], s.size[0], s.size[1], 32);
      geo.rotateX(Math.PI / 2); // three.js cylinders stand on y, URDF's on z
    } else {
      geo = new THREE.BufferGeometry();
      geo.setAttribute("position", new THREE.BufferAttribute(f32(s.vertices), 3));
      geo.setIndex(new THREE.BufferAttribute(u32(s.faces), 1));
      geo.computeVertexNormals();
    }
    const mesh = new THREE.Mesh(geo, material(s.color, opacity * s.color[3]));
    mesh.matrixAutoUpdate = false;
    mesh.matrix.fromArray(s.origin);
    return mesh;
  }

  function line(points, color, opacity) {
    const geo = new THREE.BufferGeometry();
    geo.setAttribute("position", new THREE.BufferAttribute(new Float32Array(points.flat()), 3));
    const mat = new THREE.LineBasicMaterial({ color: hex(color), transparent: opacity < 1, opacity });
    return new THREE.Line(geo, mat);
  }

  function markerObject(m) {
    const color = m.color;
    if (m.kind === "point" || m.kind === "sphere") {
      const r = m.size;
      return new THREE.Mesh(new THREE.SphereGeometry(r, 20, 12), material(color, color[3]));
    }
    if (m.kind === "plane") {
      const geo = new THREE.PlaneGeometry(2 * m.size, 2 * m.size);
      const mat = material(color, 0.3);
      mat.side = THREE.DoubleSide;
      return new THREE.Mesh(geo, mat);
    }
    if (m.kind === "axis") {
      return line([[0, 0, -m.size / 2], [0, 0, m.size / 2]], color, 1);
    }
    const g = new THREE.Group(); // frame: a triad
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]].forEach((e) => {
      g.add(line([[0, 0, 0], e.map((v) => v * m.size)], e, 1));
    });
    return g;
  }

  // demos are ghosts beside plans; a page of demos alone draws them solid
  const hasPlans = data.tracks.some((tr) => tr.kind === "plan");
  const tracks = data.tracks.map((tr, k) => {
    const ghost = tr.kind === "demo" && hasPlans;
    const opacity = ghost ? 0.25 : 1.0;
    const base = ["torchikkt", tr.kind === "demo" ? "demos" : "plans", tr.name.replace(/\//g, "_")];
    const out = { data: tr, base, poses: tr.poses ? f32(tr.poses) : null, markers: [] };
    data.links.forEach((link) => {
      const group = new THREE.Group();
      data.shapes.filter((s) => s.link === link).forEach((s) => group.add(shapeMesh(s, opacity)));
      viewer.set_object(base.concat(["robot", link]), group);
    });
    if (tr.ee) {
      const color = ghost ? [0.4, 0.4, 0.45] : [0.1, 0.3, 0.9];
      viewer.set_object(base.concat(["ee trace"]), line(tr.ee, color, ghost ? 0.6 : 1));
      const tip = new THREE.Mesh(new THREE.SphereGeometry(0.015, 16, 10), material(color, 1));
      viewer.set_object(base.concat(["ee"]), tip);
      out.tip = tip;
      out.tipColor = color;
    }
    tr.markers.forEach((m, j) => {
      const path = base.concat(["scene", m.name.replace(/\//g, "_")]);
      const obj = markerObject(m);
      viewer.set_object(path, obj);
      out.markers.push({ m, path, obj, poses: f32(m.poses), steps: new Set(m.steps) });
    });
    return out;
  });

  // --- camera: look at the middle of what is drawn
  const box = new THREE.Box3();
  tracks.forEach((tr) => {
    if (tr.poses) {
      for (let l = 0; l < L; l++) {
        const o = l * 16;
        box.expandByPoint(new THREE.Vector3(tr.poses[o + 12], tr.poses[o + 13], tr.poses[o + 14]));
      }
    }
    (tr.data.ee || []).forEach((p) => box.expandByPoint(new THREE.Vector3(p[0], p[1], p[2])));
  });
  if (!box.isEmpty()) {
    const c = box.getCenter(new THREE.Vector3());
    const r = Math.max(0.5, box.getSize(new THREE.Vector3()).length());
    // the camera lives in MeshCat's y-up frame "rotated": world (x, y, z) is (x, z, -y) there
    const d = new THREE.Vector3(0.72, 0.56, 0.42).multiplyScalar(1.05 * r); // front right, above
    // look a little left of and below the middle: the scene sits above and right of the panel
    const right = new THREE.Vector3().crossVectors(d.clone().negate(), new THREE.Vector3(0, 0, 1)).normalize();
    const up = new THREE.Vector3().crossVectors(right, d.clone().negate()).normalize();
    c.addScaledVector(right, -0.22 * r).addScaledVector(up, -0.12 * r);
    viewer.controls.target.set(c.x, c.z, -c.y);
    viewer.camera.position.set(c.x + d.x, c.z + d.z, -(c.y + d.y));
    viewer.controls.update();
  }
  viewer.set_property(["Background"], "top_color", [1, 1, 1]);
  viewer.set_property(["Background"], "bottom_color", [0.86, 0.88, 0.92]);
  viewer.scene_tree.find(["Background"]).on_update();
  // MeshCat's 20 m grid reads as a horizon line from an arm's height: off (the scene tree
  // turns it back on)
  viewer.set_property(["Grid"], "visible", false);

  // --- the time step: link poses, end-effector points, markers (faded off their steps)
  const dim = [0.55, 0.55, 0.6];
  function draw(t) {
    tracks.forEach((tr) => {
      if (tr.poses) {
        for (let l = 0; l < L; l++) {
          const o = (t * L + l) * 16;
          viewer.set_transform(tr.base.concat(["robot", data.links[l]]), tr.poses.subarray(o, o + 16));
        }
      }
      if (tr.tip) {
        const p = tr.data.ee[t];
        tr.tip.position.set(p[0], p[1], p[2]);
        const eq = Object.entries(tr.data.active).some(
          ([n, s]) => controls.plot.kindOf[n] === "equality" && s.includes(t));
        tr.tip.material.color = hex(eq ? [0.9, 0.05, 0.05] : tr.tipColor);
      }
      tr.markers.forEach((mk) => {
        const o = mk.poses.length > 16 ? t * 16 : 0;
        viewer.set_transform(mk.path, mk.poses.subarray(o, o + 16));
        if (mk.m.term !== null) {
          const on = mk.steps.has(t);
          mk.obj.traverse((node) => {
            if (node.material) {
              node.material.color = hex(on ? mk.m.color : dim);
              node.material.opacity = on ? Math.max(mk.m.color[3], 0.3) : 0.25;
              node.material.transparent = true;
            }
          });
        }
      });
    });
    viewer.set_dirty();
  }

  const controls = window.torchikktControls(data, draw);
  window.torchikkt = controls;
  controls.viewer = viewer;
  controls.data = data;
  controls.setStep(0);
  controls.ready = true;
})();
