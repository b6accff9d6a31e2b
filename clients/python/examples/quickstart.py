#!/usr/bin/env python3
"""placedb from Python in one page: create a map, add keyframes, query, re-rank, watch.

    placedb serve &                                     # in another shell
    python clients/python/examples/quickstart.py        # or: ... quickstart.py HOST:PORT

The data are synthetic (seeded): 50 keyframes of a robot driving a line, each with a
global descriptor and vision keypoints + descriptors; the query is a second robot seeing
keyframe 20 again, its image shifted by 12 pixels. With a token-protected server set
PLACEDB_TOKEN (the admin token, or a robot token for the map).
"""

from __future__ import annotations

import os
import sys

import numpy as np

import placedb

ADDRESS = sys.argv[1] if len(sys.argv) > 1 else os.environ.get("PLACEDB_ADDR", "127.0.0.1:50051")
MAP = os.environ.get("PLACEDB_MAP", "quickstart")
GLOBAL_DIM, VISION_DIM = 64, 32


def unit(a: np.ndarray) -> np.ndarray:
    out: np.ndarray = a / np.linalg.norm(a, axis=-1, keepdims=True)
    return out


def main() -> None:
    rng = np.random.default_rng(0)
    c = placedb.Client(ADDRESS, token=os.environ.get("PLACEDB_TOKEN"))

    if MAP in [m.name for m in c.list_maps()]:
        c.delete_map(MAP)
    info = c.create_map(MAP, channels={"g": (GLOBAL_DIM, "cosine")}, vision=(VISION_DIM, 2))
    print(f"created map {info.name!r} (uid {info.uid}): channels {info.channels}, vision {info.vision}")

    # 50 keyframes along the x axis, 2 m apart; each sees 40 landmarks.
    globals_ = unit(rng.normal(size=(50, GLOBAL_DIM)))
    keypoints = rng.uniform(0, 224, size=(50, 40, 2))
    descriptors = unit(rng.normal(size=(50, 40, VISION_DIM)))
    keyframes = [
        placedb.Place(
            robot="rover_a",
            session="2024-06-01",
            stamp_ns=i * 1_000_000_000,
            pose=(2.0 * i, 0.0, 0.0),
            globals={"g": globals_[i]},
            vision=(keypoints[i], descriptors[i]),
        )
        for i in range(50)
    ]
    ids = c.add_places(MAP, keyframes)
    print(f"added {len(ids)} places, ids {ids[0]}..{ids[-1]}")

    # rover_b revisits keyframe 20: a similar global descriptor, the same landmarks
    # 12 px to the right (a pure translation, which the homography recovers).
    q_global = unit(globals_[20] + 0.05 * rng.normal(size=GLOBAL_DIM))
    q_kp = keypoints[20] - np.array([12.0, 0.0])
    q_desc = unit(descriptors[20] + 0.01 * rng.normal(size=descriptors[20].shape))

    hits = c.query(MAP, q_global, k=3)
    print("retrieval only:", [(h.place_id, round(h.global_distance, 3)) for h in hits])

    hits = c.query(MAP, q_global, k=3, rerank="ransac", vision=(q_kp, q_desc), threshold=15)
    best = hits[0]
    where = best.pose.position if best.pose else "?"
    print(f"re-ranked: place {best.place_id} (pose {where}), {best.inliers_vision} inliers, match={best.is_match}")
    if best.homography is not None:
        print("homography (query -> place pixels):\n", np.round(best.homography / best.homography[2, 2], 3))

    # Only places within 10 m of (40, 0, 0), of rover_a:
    near = c.query(MAP, q_global, k=20, near=((40.0, 0.0, 0.0), 10.0), robots=["rover_a"])
    print("within 10 m of x=40:", sorted(h.place_id for h in near))

    # The change log: every add so far, in order (stop after the first five).
    with c.watch(MAP, after_seq=0) as events:
        for _, ev in zip(range(5), events):
            if ev.place is not None and ev.place.pose is not None:
                print(f"event seq {ev.seq}: {ev.kind} place {ev.place.id} at x={ev.place.pose.x}")

    try:
        c.add_places(MAP, [placedb.Place(robot="rover_a", globals={"g": np.ones(3)})])
    except placedb.Error as e:
        print(f"refused as expected: {e.code}: {e.message}")

    print("deleted", c.delete_places(MAP, ids[:10]), "places;", c.get_map(MAP).place_count, "left")
    c.close()


if __name__ == "__main__":
    main()
