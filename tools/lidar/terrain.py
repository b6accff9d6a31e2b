"""Simulated spinning-LiDAR scans of real lunar terrain, for measuring place recognition.

Why simulate: issue #26 needs LiDAR scans with exact ground-truth poses, several robots
revisiting each other's places at lateral offsets and any heading, and nothing downloaded
at run time. A ray caster over a real surface gives that, reproducibly from one seed.

The surface: scikit-image's ``skimage.data.moon()`` (512 x 512, 8-bit) used as a height
field. It is a photograph of the lunar surface, not a measured elevation model, so its
brightness stands in for height: craters, ridges and the fine grain of the regolith give
the terrain real, non-synthetic structure at every scale. Chosen scales:

* ground resolution 0.5 m/pixel -> a 255.5 m square (sample j at j * 0.5 m);
* height = intensity / 255 * 10 m after a Gaussian blur of sigma 1.5 px (0.75 m), which
  keeps the grain as ~0.1-0.3 m roughness but removes single-pixel spikes;
* rocks and outcrops (boxes and cylinders with flat tops, seeded) rasterised with a max
  into a finer 0.25 m grid; heights are looked up bilinearly in that grid.

The sensor: a level spinning LiDAR 1.8 m above the ground, 32 beams from -25 to +15 deg
(VLP-32-like) or 16 beams from -15 to +15 deg (VLP-16-like), 1500 (32 beams) or 1800
(16 beams) azimuth steps with a random start phase, 80 m range, Gaussian range noise
(sigma 2 cm) and random dropout (7 %). Returns are in the sensor frame (x forward, y left,
z up). Rays are marched at 0.25 m (<= one grid cell horizontally) and the crossing is then
refined by bisection to millimetres; rays that leave the grid return nothing.

The routes: robot A drives a closed, wobbly loop around the centre (the database); robot B
drives much of it backwards at 0-5 m lateral offsets, then turns inward to places A never
saw; robot C drives another part forwards on the inner side at 1-5 m offsets, then cuts
across the loop on a chord (crossing A's track at right angles). Keyframes every 5 m (A),
7 m (B) and 6 m (C), so query keyframes do not sit on database keyframes. Every robot's
yaw is its heading plus a few degrees of jitter.

CLI: ``python tools/lidar/terrain.py --out DIR --seed 26 [--beams 32]``.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

BASE_CELL_M = 0.5  # moon image pixel on the ground
FINE_CELL_M = 0.25  # height grid that rocks are rasterised into
HEIGHT_SCALE_M = 10.0  # intensity 255 -> 10 m
BLUR_PX = 1.5
SENSOR_HEIGHT_M = 1.8
CENTRE = np.array([128.0, 128.0])


@dataclass
class Lidar:
    """A spinning LiDAR's geometry and noise; the defaults are the 32-beam sensor."""

    beams: int = 32
    v_min_deg: float = -25.0
    v_max_deg: float = 15.0
    azimuth_steps: int = 1500
    max_range_m: float = 80.0
    min_range_m: float = 1.0
    range_sigma_m: float = 0.02
    dropout: float = 0.07

    @classmethod
    def with_beams(cls, beams: int) -> "Lidar":
        if beams == 32:
            return cls()
        if beams == 16:
            return cls(beams=16, v_min_deg=-15.0, v_max_deg=15.0, azimuth_steps=1800)
        raise ValueError("beams must be 16 or 32")


class Terrain:
    """A height grid (metres) sampled every ``cell`` metres from (0, 0), looked up bilinearly."""

    def __init__(self, heights: np.ndarray, cell: float):
        self.h = np.ascontiguousarray(heights, dtype=np.float32)
        self.cell = float(cell)
        self.extent_m = (self.h.shape[1] - 1) * self.cell  # x along columns, y along rows
        self.max_height = float(self.h.max())

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Bilinear height at (x, y); -inf outside the grid, so a ray there never hits."""
        u = np.asarray(x, dtype=np.float32) / self.cell
        v = np.asarray(y, dtype=np.float32) / self.cell
        n = self.h.shape[0] - 1
        inside = (u >= 0) & (v >= 0) & (u < n) & (v < n)
        u = np.where(inside, u, 0)
        v = np.where(inside, v, 0)
        i, j = v.astype(np.int32), u.astype(np.int32)
        fu, fv = u - j, v - i
        h = self.h
        top = h[i, j] * (1 - fu) + h[i, j + 1] * fu
        bot = h[i + 1, j] * (1 - fu) + h[i + 1, j + 1] * fu
        return np.where(inside, top * (1 - fv) + bot * fv, -np.inf)


def moon_heights() -> np.ndarray:
    """The moon image as a 0.5 m height grid (metres), lightly blurred."""
    from scipy import ndimage
    from skimage import data

    img = data.moon().astype(np.float64)
    return ndimage.gaussian_filter(img, BLUR_PX) / 255.0 * HEIGHT_SCALE_M


def add_rocks(base: np.ndarray, clear_xy: np.ndarray, rng: np.random.Generator):
    """Upsample ``base`` to the fine grid and stamp boulders and outcrops into it.

    Rocks are what a LiDAR place descriptor sees most on a bare plain, so they set the
    difficulty: ~1 boulder per 110 m^2 (0.3-1.2 m across-radius, 0.3-1.6 m tall) and ~60
    outcrops (2-6 m, 1.5-5 m tall), half boxes (rotated) and half cylinders, each top flat
    at the ground height under its centre plus its height. None is placed within 1.5 m of
    any route point (``clear_xy``), so no robot drives through a rock.
    Returns (fine heights, list of rock dicts).
    """
    from scipy import ndimage
    from scipy.spatial import cKDTree

    n = 2 * (base.shape[0] - 1) + 1
    idx = np.arange(n) / 2.0
    fine = ndimage.map_coordinates(base, np.meshgrid(idx, idx, indexing="ij"), order=1)
    extent = (n - 1) * FINE_CELL_M
    tree = cKDTree(clear_xy)
    rocks = []
    for kind, count, r_lo, r_hi, h_lo, h_hi in (("boulder", 600, 0.3, 1.2, 0.3, 1.6),
                                                ("outcrop", 60, 2.0, 6.0, 1.5, 5.0)):
        for _ in range(count):
            r = rng.uniform(r_lo, r_hi)
            c = rng.uniform(r + 1, extent - r - 1, size=2)
            if tree.query(c)[0] < r * 1.42 + 1.5:  # 1.42: a box's corner
                continue
            rocks.append(dict(kind=kind, shape=("box", "cylinder")[rng.integers(2)], x=c[0], y=c[1],
                              r=r, r2=r * rng.uniform(0.5, 1.0), angle=rng.uniform(0, np.pi),
                              height=rng.uniform(h_lo, h_hi)))
    for rock in rocks:
        lo = np.maximum(((np.array([rock["y"], rock["x"]]) - 1.5 * rock["r"]) / FINE_CELL_M).astype(int), 0)
        hi = np.minimum(((np.array([rock["y"], rock["x"]]) + 1.5 * rock["r"]) / FINE_CELL_M).astype(int) + 2, n)
        yy, xx = np.mgrid[lo[0]:hi[0], lo[1]:hi[1]] * FINE_CELL_M
        dx, dy = xx - rock["x"], yy - rock["y"]
        if rock["shape"] == "cylinder":
            inside = dx * dx + dy * dy <= rock["r"] ** 2
        else:
            ca, sa = np.cos(rock["angle"]), np.sin(rock["angle"])
            inside = (np.abs(ca * dx + sa * dy) <= rock["r"]) & (np.abs(-sa * dx + ca * dy) <= rock["r2"])
        top = fine[int(rock["y"] / FINE_CELL_M), int(rock["x"] / FINE_CELL_M)] + rock["height"]
        win = fine[lo[0]:hi[0], lo[1]:hi[1]]
        win[inside] = np.maximum(win[inside], top)
    return fine, rocks


def scan(terrain: Terrain, x: float, y: float, yaw: float, lidar: Lidar,
         rng: np.random.Generator) -> np.ndarray:
    """One revolution of the LiDAR at (x, y) facing ``yaw``: float32 N x 3, sensor frame.

    Vectorised ray marching: all rays step together in blocks of 32 samples; a ray leaves
    the active set when it first goes below the surface (a hit, then refined by 8
    bisections), leaves the grid (it can never come back: the grid is a rectangle), passes
    the maximum range, or climbs above the highest point of the terrain.
    """
    elev = np.radians(np.linspace(lidar.v_min_deg, lidar.v_max_deg, lidar.beams))
    az = rng.uniform(0, 2 * np.pi / lidar.azimuth_steps) + np.arange(lidar.azimuth_steps) * (
        2 * np.pi / lidar.azimuth_steps)
    e, a = np.meshgrid(elev, az, indexing="ij")
    d_sensor = np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], -1).reshape(-1, 3)
    cy, sy = np.cos(yaw), np.sin(yaw)
    d_world = d_sensor @ np.array([[cy, sy, 0], [-sy, cy, 0], [0, 0, 1]])  # rows: R @ d
    z0 = float(terrain.height(np.array([x]), np.array([y]))[0]) + SENSOR_HEIGHT_M
    origin = np.array([x, y, z0], dtype=np.float32)
    d_world = d_world.astype(np.float32)

    dt, block = np.float32(terrain.cell), 32
    n_rays = len(d_world)
    rng_out = np.full(n_rays, np.nan, dtype=np.float32)
    active = np.arange(n_rays)
    t0 = np.float32(lidar.min_range_m)
    steps = dt * np.arange(block, dtype=np.float32)
    while active.size and t0 < lidar.max_range_m:
        d = d_world[active]
        t = t0 + steps[None, :]  # active x block
        p = origin + d[:, None, :] * t[..., None]
        below = p[..., 2] <= terrain.height(p[..., 0], p[..., 1])
        below &= t <= lidar.max_range_m
        hit = below.any(axis=1)
        if hit.any():
            first = below[hit].argmax(axis=1)
            hi = t0 + steps[first]
            lo = np.maximum(hi - dt, lidar.min_range_m)
            dh = d[hit]
            for _ in range(8):
                mid = 0.5 * (lo + hi)
                q = origin + dh * mid[:, None]
                sub = q[:, 2] <= terrain.height(q[:, 0], q[:, 1])
                hi, lo = np.where(sub, mid, hi), np.where(sub, lo, mid)
            rng_out[active[hit]] = 0.5 * (lo + hi)
        end = p[:, -1]
        gone = ~np.isfinite(terrain.height(end[:, 0], end[:, 1]))
        gone |= (end[:, 2] > terrain.max_height) & (d[:, 2] >= 0)
        active = active[~hit & ~gone]
        t0 = t0 + block * dt
    ok = np.isfinite(rng_out) & (rng.random(n_rays) >= lidar.dropout)
    r = rng_out[ok] + rng.normal(0, lidar.range_sigma_m, ok.sum()).astype(np.float32)
    return (d_sensor[ok] * r[:, None]).astype(np.float32)


def _loop(theta: np.ndarray) -> np.ndarray:
    """Robot A's loop: a wobbly closed curve of mean radius 50 m around the centre."""
    r = 50.0 + 7.0 * np.sin(3 * theta + 0.4) + 4.0 * np.cos(2 * theta)
    return CENTRE + r[:, None] * np.stack([np.cos(theta), np.sin(theta)], -1)


def _offset(theta: np.ndarray, off_m: np.ndarray) -> np.ndarray:
    """Points of the loop at ``theta`` moved ``off_m`` along its outward normal."""
    p, q = _loop(theta), _loop(theta + 1e-4)
    tan = (q - p) / np.linalg.norm(q - p, axis=1, keepdims=True)
    normal = np.stack([tan[:, 1], -tan[:, 0]], -1)  # CCW loop: right of travel is outward
    return p + off_m[:, None] * normal


def _resample(path: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Keyframes every ``spacing`` metres along a dense polyline, with headings."""
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    at = np.arange(0.0, s[-1], spacing)
    xy = np.stack([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])], -1)
    ahead = np.stack([np.interp(at + 0.5, s, path[:, 0]), np.interp(at + 0.5, s, path[:, 1])], -1)
    behind = np.stack([np.interp(at - 0.5, s, path[:, 0]), np.interp(at - 0.5, s, path[:, 1])], -1)
    v = ahead - behind
    return xy, np.arctan2(v[:, 1], v[:, 0])


def routes(rng: np.random.Generator) -> dict[str, dict[str, np.ndarray]]:
    """The three robots' dense paths and keyframes (xy, yaw). See the module docstring."""
    th = np.linspace(0, 2 * np.pi, 4000)
    a = _loop(th)
    tb = np.linspace(1.25 * np.pi, -0.25 * np.pi, 3000)  # backwards along the loop
    b_loop = _offset(tb, 2.5 + 2.5 * np.sin((tb - tb[0]) * 50 / 12.0))  # 0-5 m, ~75 m period
    b_in = np.linspace(b_loop[-1], CENTRE + [-10.0, -5.0], 400)  # inward: places A never saw
    b = np.concatenate([b_loop, b_in[1:]])
    tc = np.linspace(0.8 * np.pi, 1.9 * np.pi, 2500)  # forwards, on the inner side
    c_loop = _offset(tc, -(3.0 + 2.0 * np.sin((tc - tc[0]) * 50 / 9.0)))  # 1-5 m inside
    chord_end = _offset(np.array([0.45 * np.pi]), np.array([-20.0]))[0]
    cross = _loop(np.array([0.15 * np.pi]))[0]
    c_chord = np.concatenate([np.linspace(c_loop[-1], CENTRE + [5.0, 0.0], 300)[1:],
                              np.linspace(CENTRE + [5.0, 0.0], cross + (cross - CENTRE) * 0.15, 300)[1:],
                              np.linspace(cross + (cross - CENTRE) * 0.15, chord_end, 400)[1:]])
    c = np.concatenate([c_loop, c_chord])
    out = {}
    for name, path, spacing in (("A", a, 5.0), ("B", b, 7.0), ("C", c, 6.0)):
        xy, yaw = _resample(path, spacing)
        yaw = yaw + np.radians(rng.uniform(-5, 5, len(yaw)))
        out[name] = dict(path=path, xy=xy, yaw=np.arctan2(np.sin(yaw), np.cos(yaw)))
    return out


def build_world(seed: int):
    """(terrain, routes, rocks) for ``seed``: the same seed gives the same world."""
    rng = np.random.default_rng([seed, 0])
    rts = routes(rng)
    clear = np.concatenate([r["path"] for r in rts.values()])
    fine, rocks = add_rocks(moon_heights(), clear, rng)
    return Terrain(fine, FINE_CELL_M), rts, rocks


def generate(out_dir, seed: int = 26, beams: int = 32, limit: int | None = None,
             preview: bool = True, verbose: bool = True) -> list[dict]:
    """Write ``out_dir``/scans/NNNN.npy, meta.json (a list, one dict per scan: id, file,
    robot, index, x, y, z, yaw) and params.json; return the meta list. ``limit`` caps
    the scans per robot (for quick tests)."""
    out = Path(out_dir)
    (out / "scans").mkdir(parents=True, exist_ok=True)
    lidar = Lidar.with_beams(beams)
    t_start = time.perf_counter()
    terrain, rts, rocks = build_world(seed)
    t_world = time.perf_counter() - t_start
    meta, times, sizes, first_scan = [], [], [], None
    for robot, r in rts.items():
        for i, ((x, y), yaw) in enumerate(zip(r["xy"][:limit], r["yaw"][:limit])):
            sid = len(meta)
            t = time.perf_counter()
            pts = scan(terrain, x, y, yaw, lidar, np.random.default_rng([seed, 1, sid]))
            times.append(time.perf_counter() - t)
            sizes.append(len(pts))
            first_scan = pts if first_scan is None else first_scan
            np.save(out / "scans" / f"{sid:04d}.npy", pts)
            z = float(terrain.height(np.array([x]), np.array([y]))[0]) + SENSOR_HEIGHT_M
            meta.append(dict(id=sid, file=f"scans/{sid:04d}.npy", robot=robot, index=i,
                             x=float(x), y=float(y), z=z, yaw=float(yaw)))
    (out / "meta.json").write_text(json.dumps(meta, indent=1))
    params = dict(seed=seed, lidar=asdict(lidar), base_cell_m=BASE_CELL_M, fine_cell_m=FINE_CELL_M,
                  height_scale_m=HEIGHT_SCALE_M, blur_px=BLUR_PX, sensor_height_m=SENSOR_HEIGHT_M,
                  extent_m=terrain.extent_m, rocks=len(rocks), world_s=t_world,
                  scan_s_mean=float(np.mean(times)), scan_s_max=float(np.max(times)),
                  points_mean=float(np.mean(sizes)), points_min=int(np.min(sizes)))
    (out / "params.json").write_text(json.dumps(params, indent=1))
    if verbose:
        db = [m for m in meta if m["robot"] == "A"]
        q = [m for m in meta if m["robot"] != "A"]
        counts = {k: sum(m["robot"] == k for m in meta) for k in rts}
        print(f"world: {terrain.extent_m:.1f} m square, {len(rocks)} rocks, built in {t_world:.1f} s")
        print(f"scans: {len(meta)} {counts}; points/scan mean {np.mean(sizes):.0f} "
              f"min {np.min(sizes)} max {np.max(sizes)}")
        print(f"time/scan: mean {np.mean(times):.2f} s, max {np.max(times):.2f} s")
        for radius in (5.0, 10.0):
            n = sum(len(m) > 0 for m in truth(db, q, radius))
            print(f"queries (B, C) with a database (A) scan within {radius:.0f} m: {n} of {len(q)}")
    if preview:
        save_preview(out, terrain, rts, first_scan)
    return meta


def load(data_dir) -> tuple[list[np.ndarray], list[dict]]:
    """(scans, meta) of a dataset folder; scans[i] belongs to meta[i]."""
    d = Path(data_dir)
    meta = json.loads((d / "meta.json").read_text())
    return [np.load(d / m["file"]) for m in meta], meta


def truth(meta_db: list[dict], meta_q: list[dict], radius_m: float = 5.0) -> list[np.ndarray]:
    """For each query, the database indices whose sensor position (3-D) lies within
    ``radius_m`` of the query's, nearest first: the place-recognition ground truth."""
    pos = lambda meta: np.array([[m["x"], m["y"], m["z"]] for m in meta], dtype=np.float64).reshape(-1, 3)
    dist = np.linalg.norm(pos(meta_q)[:, None, :] - pos(meta_db)[None, :, :], axis=2)
    near = [np.flatnonzero(row <= radius_m) for row in dist]
    return [n[np.argsort(row[n], kind="stable")] for n, row in zip(near, dist)]


def pose(m: dict) -> np.ndarray:
    """A scan's sensor pose (4 x 4, sensor -> world): yaw about z, position x, y, z."""
    c, s = np.cos(m["yaw"]), np.sin(m["yaw"])
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = [m["x"], m["y"], m["z"]]
    return T


def relative_transform(m_db: dict, m_q: dict) -> np.ndarray:
    """The true query -> database transform (4 x 4): p_db = T @ p_q, i.e. rotation about
    z by yaw_q - yaw_db, translation R_db^T (t_q - t_db), ground height difference included."""
    return np.linalg.inv(pose(m_db)) @ pose(m_q)


def true_pairs(meta_db: list[dict], meta_q: list[dict], radius_m: float = 5.0) -> list[tuple[int, int]]:
    """(query index, nearest database index) for every query with a match within radius."""
    return [(qi, int(m[0])) for qi, m in enumerate(truth(meta_db, meta_q, radius_m)) if len(m)]


def save_preview(out: Path, terrain: Terrain, rts: dict, pts: np.ndarray | None) -> None:
    """preview_terrain.png (hill-shaded heights with the routes) and preview_scan.png (the
    first scan from above, coloured by height), for a person to look at; skipped quietly
    when matplotlib is missing."""
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        from matplotlib.colors import LightSource
    except ImportError:
        return
    fig, ax = plt.subplots(figsize=(9, 9))
    shade = LightSource(azdeg=315, altdeg=35).shade(terrain.h, plt.cm.gist_earth, vert_exag=2,
                                                    blend_mode="soft", vmin=0, vmax=terrain.max_height)
    ax.imshow(shade, origin="lower", extent=[0, terrain.extent_m, 0, terrain.extent_m])
    for (name, r), col in zip(rts.items(), ("tab:red", "tab:cyan", "yellow")):
        ax.plot(r["path"][:, 0], r["path"][:, 1], color=col, lw=1)
        ax.quiver(r["xy"][:, 0], r["xy"][:, 1], np.cos(r["yaw"]), np.sin(r["yaw"]), color=col,
                  scale=40, width=0.003, label=f"robot {name} ({len(r['xy'])} keyframes)")
    ax.set(xlabel="x (m)", ylabel="y (m)", title="moon() as terrain (0.5 m/px, 0-10 m) + rocks; routes")
    ax.legend(loc="upper right")
    fig.savefig(out / "preview_terrain.png", dpi=90, bbox_inches="tight")
    plt.close(fig)
    if pts is not None and len(pts):
        fig, ax = plt.subplots(figsize=(9, 9))
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=pts[:, 2], s=0.3, cmap="viridis", vmin=-3, vmax=4)
        ax.set_aspect("equal")
        ax.set(xlim=(-80, 80), ylim=(-80, 80), xlabel="x forward (m)", ylabel="y left (m)",
               title=f"scan 0 from above, sensor frame ({len(pts)} returns)")
        fig.colorbar(sc, ax=ax, label="z (m)", shrink=0.8)
        fig.savefig(out / "preview_scan.png", dpi=90, bbox_inches="tight")
        plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", required=True)
    ap.add_argument("--seed", type=int, default=26)
    ap.add_argument("--beams", type=int, default=32, choices=(16, 32))
    ap.add_argument("--limit", type=int, default=None, help="at most this many scans per robot")
    ap.add_argument("--no-preview", action="store_true")
    args = ap.parse_args()
    generate(args.out, args.seed, args.beams, args.limit, preview=not args.no_preview)


if __name__ == "__main__":
    main()
