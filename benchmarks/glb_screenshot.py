"""Open a scene.glb in a real browser (three.js's GLTFLoader in headless Chromium, through playwright) and save a
screenshot: the view of the first camera (from a little behind it) and an overview from above, side by side.

    pip install playwright            # the Python package only; no `playwright install`: Debian's chromium is used
    apt-get install -y chromium
    python benchmarks/glb_screenshot.py /tmp/room/scene.glb -o docs/img/room_textured.png

three.js comes from npm (``npm pack three@VERSION``, unpacked into a cache folder, or ``--three DIR`` holding an
unpacked package); a local http.server serves it with a small page that loads the GLB. The page fails loudly
(non-zero exit) when the GLB does not load, when a console error is printed, or when no plane has a texture but
``--expect-texture`` was given. Not part of the test suite (CI has no Chromium).
"""

from __future__ import annotations

import argparse
import functools
import http.server
import io
import json
import os
import shutil
import subprocess
import tarfile
import tempfile
import threading
from pathlib import Path

THREE_VERSION = "0.188.0"

PAGE = """<!doctype html>
<html><head><meta charset="utf-8"><link rel="icon" href="data:,">
<style>html,body{margin:0;background:#202020;overflow:hidden}</style>
<script type="importmap">{"imports": {"three": "./three/build/three.module.js",
                                      "three/addons/": "./three/examples/jsm/"}}</script></head>
<body><script type="module">
import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
const params = new URLSearchParams(location.search);
const W = +params.get('w'), H = +params.get('h'), lit = params.get('lit') === '1';
const renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
renderer.setSize(W, H); renderer.setPixelRatio(1); document.body.appendChild(renderer.domElement);
const scene = new THREE.Scene(); scene.background = new THREE.Color(0x202020);
if (lit) { scene.add(new THREE.HemisphereLight(0xffffff, 0x444444, 2.5)); }
new GLTFLoader().load('scene.glb', (gltf) => {
  const root = gltf.scene; scene.add(root); root.updateMatrixWorld(true);
  const info = {planes: 0, textured: 0, images: (gltf.parser.json.images || []).map(i => i.mimeType)};
  let cam0 = null; const xs = [], ys = [], zs = [];
  root.traverse((o) => {
    if (o.name === 'camera_0') cam0 = o;
    const rig = o.name.startsWith('camera_') || o.name === 'trajectory';
    if (rig && params.get('cameras') !== '1') o.visible = false;
    if (o.isMesh && o.name.startsWith('plane_')) {
      info.planes += 1; if (o.material.map) info.textured += 1;
      const pos = o.geometry.attributes.position, v = new THREE.Vector3();
      for (let i = 0; i < pos.count; i++) {
        v.fromBufferAttribute(pos, i).applyMatrix4(o.matrixWorld); xs.push(v.x); ys.push(v.y); zs.push(v.z);
      }
      // the overview culls the planes' backs (their fronts face the cameras): a doll's house, walls and ceiling
      // seen from outside let the room show through
      const side = params.get('view') === 'first' ? THREE.DoubleSide : THREE.FrontSide;
      if (!lit) {  // unlit: the texture (or vertex colour) as it is, like a photograph
        o.material = new THREE.MeshBasicMaterial({map: o.material.map, vertexColors: o.material.vertexColors, side});
      } else {
        o.material.side = side;
      }
    }
  });
  const extras = gltf.parser.json.scenes[0].extras || {};
  const K = extras.K, h0 = extras.height || H;
  const vfov = K ? 2 * Math.atan(h0 / (2 * K[1][1])) * 180 / Math.PI : 60;
  const view = params.get('view');
  const camera = new THREE.PerspectiveCamera(view === 'first' ? Math.min(vfov * 1.25, 100) : 50, W / H, 0.02, 500);
  const m = cam0 ? cam0.matrixWorld : new THREE.Matrix4();
  const eye = new THREE.Vector3().setFromMatrixPosition(m);
  const fwd = new THREE.Vector3(0, 0, -1).transformDirection(m), up = new THREE.Vector3(0, 1, 0).transformDirection(m);
  if (view === 'first') {
    camera.position.copy(eye).addScaledVector(fwd, -0.5); camera.up.copy(up);
    camera.lookAt(eye.clone().add(fwd));
  } else {
    // the middle 80% of the plane vertices on each axis: a few far-off planes do not shrink the room to a dot
    const q = (a, f) => { const s = Float64Array.from(a).sort(); return s[Math.floor(f * (s.length - 1))]; };
    const lo = new THREE.Vector3(q(xs, 0.1), q(ys, 0.1), q(zs, 0.1));
    const hi = new THREE.Vector3(q(xs, 0.9), q(ys, 0.9), q(zs, 0.9));
    const centre = lo.clone().add(hi).multiplyScalar(0.5), size = hi.clone().sub(lo).length();
    const flat = new THREE.Vector3(fwd.x, 0, fwd.z).normalize();  // glTF is y-up
    camera.position.copy(centre).addScaledVector(flat, -0.7 * size).add(new THREE.Vector3(0, 0.8 * size, 0));
    camera.lookAt(centre);
  }
  renderer.render(scene, camera);
  window.__info = info; window.__ready = true;
}, undefined, (err) => { window.__error = String(err); window.__ready = true; });
</script></body></html>
"""


def three_package(folder: str | None) -> Path:
    """An unpacked three.js npm package: ``folder``, or ``npm pack three@THREE_VERSION`` into a cache."""
    if folder:
        return Path(folder)
    cache = Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "seqplanes" / f"three-{THREE_VERSION}"
    if not (cache / "package" / "build" / "three.module.js").exists():
        cache.mkdir(parents=True, exist_ok=True)
        subprocess.run(["npm", "pack", f"three@{THREE_VERSION}"], cwd=cache, check=True, capture_output=True)
        with tarfile.open(cache / f"three-{THREE_VERSION}.tgz") as tar:
            tar.extractall(cache, filter="data")
    return cache / "package"


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args) -> None:
        pass


def serve(folder: Path) -> tuple[http.server.ThreadingHTTPServer, int]:
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    return server, server.server_address[1]


def screenshot(glb: Path, out: Path, *, three: Path, size: tuple[int, int], chromium: str, lit: bool,
               cameras: bool, expect_texture: bool, colors: int) -> dict:
    from PIL import Image
    from playwright.sync_api import sync_playwright

    w, h = size
    with tempfile.TemporaryDirectory(prefix="glb-shot-") as tmp:
        root = Path(tmp)
        (root / "index.html").write_text(PAGE)
        os.symlink(glb.resolve(), root / "scene.glb")
        os.symlink(three.resolve(), root / "three")
        server, port = serve(root)
        shots, infos, errors = [], [], []
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch(executable_path=chromium, args=[
                    "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--ignore-gpu-blocklist"])
                page = browser.new_page(viewport={"width": w, "height": h})
                page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
                page.on("pageerror", lambda e: errors.append(str(e)))
                for view in ("first", "overview"):
                    url = (f"http://127.0.0.1:{port}/index.html?w={w}&h={h}&view={view}&lit={int(lit)}"
                           f"&cameras={int(cameras)}")
                    page.goto(url)
                    page.wait_for_function("window.__ready === true", timeout=300_000)
                    error = page.evaluate("window.__error || null")
                    if error:
                        raise SystemExit(f"{glb}: three.js could not load it: {error}")
                    infos.append(page.evaluate("window.__info"))
                    shots.append(Image.open(io.BytesIO(page.locator("canvas").screenshot())).convert("RGB"))
                browser.close()
        finally:
            server.shutdown()
    if errors:
        raise SystemExit(f"{glb}: console errors: {errors[:5]}")
    info = infos[0]
    if expect_texture and not info["textured"]:
        raise SystemExit(f"{glb}: no plane has a texture ({info})")
    both = Image.new("RGB", (2 * w + 8, h), (255, 255, 255))
    both.paste(shots[0], (0, 0))
    both.paste(shots[1], (w + 8, 0))
    if colors:  # a palette keeps the PNG at a few hundred kB
        both = both.quantize(colors, dither=Image.Dither.FLOYDSTEINBERG)
    out.parent.mkdir(parents=True, exist_ok=True)
    both.save(out, optimize=True)
    return {"glb": str(glb), "png": str(out), "png_bytes": out.stat().st_size} | info


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("glb", help="scene.glb to open")
    ap.add_argument("-o", "--out", required=True, help="PNG to write")
    ap.add_argument("--size", default="640x420", help="each view's size WxH (default 640x420)")
    ap.add_argument("--three", help="an unpacked three.js npm package (default: npm pack into ~/.cache/seqplanes)")
    ap.add_argument("--chromium", default=shutil.which("chromium") or "/usr/bin/chromium")
    ap.add_argument("--lit", action="store_true", help="keep the GLB's PBR materials under a hemisphere light "
                    "(default: unlit, textures shown as they are)")
    ap.add_argument("--cameras", action="store_true", help="also draw the camera frustums and the trajectory")
    ap.add_argument("--expect-texture", action="store_true", help="fail when no plane is textured")
    ap.add_argument("--colors", type=int, default=256, help="palette colours of the PNG (0: full colour)")
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    print(json.dumps(screenshot(Path(args.glb), Path(args.out), three=three_package(args.three), size=(w, h),
                                chromium=args.chromium, lit=args.lit, cameras=args.cameras,
                                expect_texture=args.expect_texture, colors=args.colors)))


if __name__ == "__main__":
    main()
