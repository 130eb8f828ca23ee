#!/usr/bin/env python3
"""A small UAVDark135-format benchmark made of real photographs, by day and at night: a check of the
quickstart's models on images no generated data resembles by construction (issue 25).

Each sequence: a photographed background (one Debian wallpaper photograph) seen by a simulated UAV camera that
pans, zooms and turns slowly and shakes; the target is a region cut from another photograph (an ellipse or a
rounded box with a soft edge and a faint shadow), moving smoothly and changing scale; in some sequences a
look-alike region of the same photograph moves beside it, a strip cut from a third photograph slides across and
occludes it, and it leaves the view for a few frames. The night benchmark is the same frames rendered by the
generator's own night camera, `dcpt data night` (one seed per sequence), so the check measures what the
quickstart trains on.

The photographs come from two Debian packages, neither of which the quickstart uses (its scenes over photographs
use the ones compiled into dcpt-data, from lomiri-wallpapers: crates/dcpt-data/assets/photos/SOURCES.md):
  mate-backgrounds 1.26.0-1 (usr/share/backgrounds/mate/nature/*.jpg): GPL-2+ (see its copyright file);
  plasma-workspace-wallpapers 4:5.27.5-2 (usr/share/wallpapers/<Name>/contents/images/): the photographs
  listed in PLASMA_PHOTOS, each under the licence in its metadata (LGPL-3 / CC-BY-SA-4.0 family, see the
  package's copyright file).
The script writes a sources.txt beside the benchmark naming every file used and the package's copyright file.

Usage:
  cd /tmp/photos && apt-get download mate-backgrounds plasma-workspace-wallpapers
  dpkg-deb -x mate-backgrounds_*.deb x && dpkg-deb -x plasma-workspace-wallpapers_*.deb x
  python3 scripts/photo_benchmark.py --photos /tmp/photos/x --out /tmp/photo-bench --dcpt target/release/dcpt
  # then, with a quickstart's models (Base = runs/foundation, DCPT = runs/prompt):
  python3 scripts/photo_benchmark.py --score --out /tmp/photo-bench --dcpt target/release/dcpt \
      --runs /tmp/qs/quickstart/runs
"""

import argparse
import glob
import json
import math
import os
import random
import shutil
import subprocess
import sys

import numpy as np
from PIL import Image, ImageDraw, ImageFilter

W, H = 320, 240
MATE_DIR = "usr/share/backgrounds/mate/nature"
PLASMA_DIR = "usr/share/wallpapers"
# The plasma wallpapers that are photographs (the others are renders and drawings).
PLASMA_PHOTOS = [
    "BytheWater", "ColdRipple", "ColorfulCups", "EveningGlow", "FallenLeaf", "Grey", "Kite",
    "OneStandsOut", "Path", "summer_1am",
]


def photo_files(root):
    files = sorted(glob.glob(os.path.join(root, MATE_DIR, "*.jpg")))
    for name in PLASMA_PHOTOS:
        images = sorted(glob.glob(os.path.join(root, PLASMA_DIR, name, "contents/images/*.jpg")))
        if not images:
            sys.exit(f"{root}: no {PLASMA_DIR}/{name}/contents/images/*.jpg (extract plasma-workspace-wallpapers)")
        # The size closest to 1920 wide: enough detail for a 320-pixel view and its zoom.
        images.sort(key=lambda f: abs(Image.open(f).size[0] - 1920))
        files.append(images[0])
    if len(files) < 12:
        sys.exit(f"{root}: found {len(files)} photographs; extract mate-backgrounds and plasma-workspace-wallpapers")
    return files


def load(path, width):
    im = Image.open(path).convert("RGB")
    h = round(im.size[1] * width / im.size[0])
    return im.resize((width, h), Image.LANCZOS)


def textured_crop(rng, photo, w, h, tries=12):
    """The crop of `photo` of size w x h with the most texture (gradient energy) of a few random ones: an
    object-like region rather than a patch of sky."""
    arr = np.asarray(photo, dtype=np.float32)
    best, best_e = None, -1.0
    for _ in range(tries):
        x = rng.randrange(0, photo.size[0] - w)
        y = rng.randrange(0, photo.size[1] - h)
        g = arr[y:y + h, x:x + w].mean(axis=2)
        e = float(np.abs(np.diff(g, axis=0)).mean() + np.abs(np.diff(g, axis=1)).mean())
        if e > best_e:
            best, best_e = (x, y), e
    x, y = best
    return photo.crop((x, y, x + w, y + h))


def shape_mask(w, h, ellipse):
    m = Image.new("L", (w * 4, h * 4), 0)
    d = ImageDraw.Draw(m)
    if ellipse:
        d.ellipse((0, 0, w * 4 - 1, h * 4 - 1), fill=255)
    else:
        d.rounded_rectangle((0, 0, w * 4 - 1, h * 4 - 1), radius=min(w, h), fill=255)
    return m.resize((w, h), Image.LANCZOS).filter(ImageFilter.GaussianBlur(0.6))


class Mover:
    def __init__(self, rng, base, aspect):
        self.size = (base * math.sqrt(aspect), base / math.sqrt(aspect))
        self.pos = [rng.uniform(0.3, 0.7) * W, rng.uniform(0.3, 0.7) * H]
        self.vel = [rng.uniform(-2.5, 2.5), rng.uniform(-1.8, 1.8)]
        self.phase = rng.uniform(0, 2 * math.pi)
        self.speed = rng.uniform(0.03, 0.07)
        self.amp = rng.uniform(0.1, 0.3)

    def step(self, rng, keep_inside=True):
        self.vel[0] = max(-3.5, min(3.5, self.vel[0] + rng.uniform(-0.4, 0.4)))
        self.vel[1] = max(-2.5, min(2.5, self.vel[1] + rng.uniform(-0.3, 0.3)))
        self.pos[0] += self.vel[0]
        self.pos[1] += self.vel[1]
        if keep_inside:
            bw, bh = self.size[0] * 0.75, self.size[1] * 0.75
            if not bw <= self.pos[0] <= W - bw:
                self.vel[0] = -self.vel[0]
                self.pos[0] = min(max(self.pos[0], bw), W - bw)
            if not bh <= self.pos[1] <= H - bh:
                self.vel[1] = -self.vel[1]
                self.pos[1] = min(max(self.pos[1], bh), H - bh)
        self.phase += self.speed

    def box(self, zoom):
        s = (1 + self.amp * math.sin(self.phase)) * zoom
        w, h = self.size[0] * s, self.size[1] * s
        return [self.pos[0] - w / 2, self.pos[1] - h / 2, w, h]


def paste(frame, patch, mask, box):
    w, h = max(2, round(box[2])), max(2, round(box[3]))
    p, m = patch.resize((w, h), Image.BILINEAR), mask.resize((w, h), Image.BILINEAR)
    x, y = round(box[0]), round(box[1])
    # A faint shadow below and right of the object: it stands on the ground.
    shadow = Image.new("RGB", (w, h), (0, 0, 0))
    frame.paste(shadow, (x + max(1, w // 12), y + max(1, h // 12)), m.point(lambda v: v * 0.35))
    frame.paste(p, (x, y), m)
    return m, (x, y)


def make_sequence(rng, photos, index, frames, day_dir):
    bg_i, tg_i, oc_i = rng.sample(range(len(photos)), 3)
    background = load(photos[bg_i], 960)
    target_photo = load(photos[tg_i], 640)
    base = rng.uniform(0.14, 0.26) * H
    aspect = rng.uniform(0.6, 1.6)
    tw, th = round(base * math.sqrt(aspect)), round(base / math.sqrt(aspect))
    ellipse = rng.random() < 0.5
    target = textured_crop(rng, target_photo, tw * 2, th * 2)
    mask = shape_mask(tw * 2, th * 2, ellipse)
    mover = Mover(rng, base, aspect)
    look_alike = None
    if rng.random() < 0.5:
        look_alike = (textured_crop(rng, target_photo, tw * 2, th * 2), Mover(rng, base, aspect))
    strip = None
    if rng.random() < 0.6:
        sw = round(base * rng.uniform(0.3, 0.6))
        strip_photo = load(photos[oc_i], 640)
        strip = (textured_crop(rng, strip_photo, sw, H, tries=4), rng.randrange(0, frames // 2),
                 rng.uniform(3, 6) * rng.choice([-1, 1]), sw)
    # Out of view: for a stretch the target's path leaves the frame and comes back.
    leave = (rng.randrange(frames // 3, frames - 16), rng.randrange(8, 14)) if rng.random() < 0.4 else None
    cam = [background.size[0] / 2, background.size[1] / 2]
    cam_vel = [rng.uniform(-1.5, 1.5), rng.uniform(-1.0, 1.0)]
    zoom_phase, zoom_speed, zoom_amp = rng.uniform(0, 6.3), rng.uniform(0.01, 0.04), rng.uniform(0.0, 0.15)
    angle, turn = rng.uniform(-0.05, 0.05), rng.uniform(-0.004, 0.004)
    view = rng.uniform(1.4, 2.2)  # background pixels per frame pixel at zoom 1
    anno = []
    direction, out_speed = 1.0, 0.0
    os.makedirs(day_dir, exist_ok=True)
    for t in range(frames):
        zoom = 1 + zoom_amp * math.sin(zoom_phase)
        scale = view / zoom
        c, s = math.cos(angle) * scale, math.sin(angle) * scale
        sx, sy = rng.gauss(0, 0.5), rng.gauss(0, 0.5)
        # Frame (x, y) -> background: cam + R * scale * ((x, y) - centre).
        cx, cy = W / 2 + sx, H / 2 + sy
        coeffs = (c, -s, cam[0] - c * cx + s * cy, s, c, cam[1] - s * cx - c * cy)
        frame = background.transform((W, H), Image.AFFINE, coeffs, Image.BILINEAR)
        if look_alike is not None:
            paste(frame, look_alike[0], mask, look_alike[1].box(zoom))
        box = mover.box(zoom)
        box[0] += sx
        box[1] += sy
        m, (px, py) = paste(frame, target, mask, box)
        total = float(np.asarray(m, dtype=np.float32).sum())
        mm = np.zeros((H, W), np.float32)
        mx0, my0 = max(px, 0), max(py, 0)
        mx1, my1 = min(px + m.size[0], W), min(py + m.size[1], H)
        if mx1 > mx0 and my1 > my0:
            mm[my0:my1, mx0:mx1] = np.asarray(m, np.float32)[my0 - py:my1 - py, mx0 - px:mx1 - px]
        if strip is not None and t >= strip[1]:
            patch, start, speed, sw = strip
            x0 = (-sw + (t - start) * speed) if speed > 0 else (W + (t - start) * speed)
            frame.paste(patch, (round(x0), 0))
            mm[:, max(0, round(x0)):max(0, round(x0) + sw)] = 0
        visible = mm.sum() / max(total, 1.0)
        x0, y0 = max(box[0], 0.0), max(box[1], 0.0)
        x1, y1 = min(box[0] + box[2], W), min(box[1] + box[3], H)
        if visible < 0.1 or x1 - x0 < 2 or y1 - y0 < 2:
            anno.append("NaN,NaN,NaN,NaN")
        else:
            anno.append(f"{x0:.4f},{y0:.4f},{x1 - x0:.4f},{y1 - y0:.4f}")
        frame.save(os.path.join(day_dir, f"{t + 1:05d}.jpg"), quality=90)
        # Advance.
        away = leave is not None and leave[0] <= t < leave[0] + leave[1]
        if away:
            start, length = leave
            if t == start:
                # Out past the nearest edge in the first half of the stretch, back in the second.
                direction = 1.0 if mover.pos[0] > W / 2 else -1.0
                dist = (W - mover.pos[0] if direction > 0 else mover.pos[0]) + box[2]
                out_speed = dist / (length / 2)
            mover.pos[0] += direction * out_speed * (1 if t < start + length // 2 else -1)
            mover.phase += mover.speed
        else:
            mover.step(rng)
        if look_alike is not None:
            look_alike[1].step(rng)
        zoom_phase += zoom_speed
        angle += turn
        if abs(angle) > 0.15:
            turn = -turn
        lim_x = background.size[0] / 2 - W * view * 0.7
        lim_y = background.size[1] / 2 - H * view * 0.7
        for k, lim in ((0, lim_x), (1, lim_y)):
            cam_vel[k] = max(-2.0, min(2.0, cam_vel[k] + rng.uniform(-0.2, 0.2)))
            cam[k] += cam_vel[k]
            centre = background.size[k] / 2
            if abs(cam[k] - centre) > max(lim, 0.0):
                cam_vel[k] = -cam_vel[k]
                cam[k] = centre + math.copysign(max(lim, 0.0), cam[k] - centre)
    return anno, (photos[bg_i], photos[tg_i], photos[oc_i])


def build(a):
    photos = photo_files(a.photos)
    if os.path.exists(a.out):
        sys.exit(f"{a.out} exists; choose a new folder")
    rng = random.Random(a.seed)
    day, night = os.path.join(a.out, "day"), os.path.join(a.out, "night")
    sources = ["sequence,background,target,occluder"]
    for i in range(a.sequences):
        name = f"photo{i + 1:03d}"
        day_seq = os.path.join(day, "data_seq", name)
        anno, used = make_sequence(rng, photos, i, a.frames, day_seq)
        for root in (day, night):
            os.makedirs(os.path.join(root, "anno"), exist_ok=True)
            with open(os.path.join(root, "anno", name + ".txt"), "w") as f:
                f.write("\n".join(anno) + "\n")
        subprocess.run([a.dcpt, "data", "night", "--in", day_seq, "--out",
                        os.path.join(night, "data_seq", name), "--seed", str(a.seed * 1000 + i), "--quiet"],
                       check=True)
        sources.append(",".join([name] + [os.path.relpath(p, a.photos) for p in used]))
    with open(os.path.join(a.out, "sources.txt"), "w") as f:
        f.write("Photographs from Debian packages mate-backgrounds 1.26.0-1 (GPL-2+) and "
                "plasma-workspace-wallpapers 4:5.27.5-2 (licences in usr/share/doc/<package>/copyright)\n")
        f.write("\n".join(sources) + "\n")
    print(f"wrote {a.sequences} sequences of {a.frames} frames by day and at night to {a.out}")


def success_per_sequence(scores):
    """{tracker: [success AUC of each sequence]} from a `dcpt score --json` report."""
    out = {}
    for seq in sorted(scores["sequences"]):
        for tracker, v in scores["sequences"][seq].items():
            out.setdefault(tracker, []).append(v["success_auc"])
    return out


def score(a):
    table = {}
    for when in ("day", "night"):
        bench = os.path.join(a.out, when)
        results = os.path.join(a.out, "results-" + a.tag, when)
        for name, run in (("Base", "foundation"), ("DCPT", "prompt")):
            run_dir = os.path.join(a.runs, run)
            if not os.path.exists(os.path.join(results, name)):
                subprocess.run([a.dcpt, "eval", "--bench", "uavdark135", "--data-root", bench, "--weights",
                                os.path.join(run_dir, "weights.safetensors"), "--config",
                                os.path.join(run_dir, "config.toml"), "--name", name, "--precision", "fp32",
                                "--out", results, "--quiet"], check=True)
        js = os.path.join(results, "scores.json")
        subprocess.run([a.dcpt, "score", "--bench", "uavdark135", "--data-root", bench, "--results", results,
                        "--trackers", "Base,DCPT", "--json", js], check=True, stdout=subprocess.DEVNULL)
        with open(js) as f:
            s = json.load(f)
        table[when] = s
    print(f"\nReal photographs ({a.out}), models of {a.runs} (success AUC / precision):\n")
    print("| tracker | photos by day | photos at night |")
    print("|---|---|---|")
    for name in ("Base", "DCPT"):
        d, n = table["day"]["trackers"][name], table["night"]["trackers"][name]
        print(f"| {name} | {d['success_auc']:.2f} / {d['precision_20px']:.2f} | "
              f"{n['success_auc']:.2f} / {n['precision_20px']:.2f} |")
    for when in ("day", "night"):
        per = success_per_sequence(table[when])
        for name, vals in per.items():
            vals = np.array(vals, dtype=np.float64)
            n = len(vals)
            if n > 1:
                # Leaving one sequence out moves the per-sequence mean by (value - mean) / (n - 1).
                loo = np.abs(vals - vals.mean()).max() / (n - 1)
                print(f"{when} {name}: {n} sequences, per-sequence mean {vals.mean():.2f}; leaving one out moves "
                      f"it by up to {loo:.2f}; standard error {vals.std(ddof=1) / math.sqrt(n):.2f}")
    night = success_per_sequence(table["night"])
    if "Base" in night and "DCPT" in night:
        gain = np.array(night["DCPT"]) - np.array(night["Base"])
        print(f"night DCPT - Base per sequence: mean {gain.mean():.2f}, standard error "
              f"{gain.std(ddof=1) / math.sqrt(len(gain)):.2f}, better on {(gain > 0).sum()} of {len(gain)}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--photos", help="folder the two packages were extracted into (dpkg-deb -x)")
    p.add_argument("--out", required=True)
    p.add_argument("--dcpt", default="target/release/dcpt")
    p.add_argument("--sequences", type=int, default=24)
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=25)
    p.add_argument("--score", action="store_true", help="score a quickstart's models on a built benchmark")
    p.add_argument("--runs", help="the quickstart's runs folder (foundation/ and prompt/)")
    p.add_argument("--tag", default="run", help="results go to <out>/results-<tag>/")
    a = p.parse_args()
    if a.score:
        if not a.runs:
            sys.exit("--score needs --runs")
        score(a)
    else:
        if not a.photos:
            sys.exit("building needs --photos")
        build(a)


if __name__ == "__main__":
    main()
