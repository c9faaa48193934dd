#!/usr/bin/env python3
"""Capsules that hold the UR10's URDF collision meshes, for the whole-arm planner's body points.

Each link's mesh (`ur_description` in PyPI's `example-robot-data`), sampled on every triangle
at 5 mm, is expressed in the DH frame that carries it (checked constant over random
configurations). The upper arm and the forearm
are split into their tube and the joint housings at each end (cylinders along the joint axis,
which is the DH frame's z): a vertex within a housing's reach of a joint goes to that housing's
capsule, the rest to the tube's. Every other link is one capsule along its longest extent.
A housing's axis is its joint's. Each capsule's radius is its samples' largest distance from its axis, rounded up to the next
millimetre plus 2 mm; the script then checks every sample against the union and prints the
table `geom::arm_body::LINK_CAPSULES` holds.

    pip install pin example-robot-data
    python3 scripts/fit_arm_capsules.py
"""

import math
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(__file__))
import arm_mesh_check as A  # noqa: E402  (its DH chain and the robot-data lookup)

import pinocchio as pin  # noqa: E402

CARRIER = {
    "shoulder_link_0": 1,
    "upper_arm_link_0": 2,
    "forearm_link_0": 3,
    "wrist_1_link_0": 4,
    "wrist_2_link_0": 5,
    "wrist_3_link_0": 6,
}
# Joint positions along the DH x axis of the two long links' frames: elbow at 0 and shoulder at
# −a2 in frame 2; wrist 1 at 0 and elbow at −a3 in frame 3.
HOUSINGS = {"upper_arm_link_0": [0.0, -A.DH_A[1]], "forearm_link_0": [0.0, -A.DH_A[2]]}
HOUSING_REACH = 0.09


def dh_frames(q):
    t = np.eye(4)
    out = [t.copy()]
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(A.DH_ALPHA[i]), math.sin(A.DH_ALPHA[i])
        t = t @ np.array(
            [[ct, -st * ca, st * sa, A.DH_A[i] * ct], [st, ct * ca, -ct * sa, A.DH_A[i] * st], [0, sa, ca, A.DH_D[i]], [0, 0, 0, 1]]
        )
        out.append(t.copy())
    return out


def seg_dist(p, a, b):
    ab = b - a
    t = np.clip(((p - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
    return np.linalg.norm(p - (a + np.outer(t, ab)), axis=1)


def capsule_along(v, axis):
    """The capsule along `axis` through the vertices' mid-range that holds them."""
    lo, hi = v.min(0), v.max(0)
    c = (lo + hi) / 2
    a, b = c.copy(), c.copy()
    a[axis], b[axis] = lo[axis], hi[axis]
    return a, b, seg_dist(v, a, b).max()


def surface_samples(mesh, step=0.005):
    """The mesh's vertices and points on each triangle at most about `step` apart: a capsule
    holding them holds the surface (not just its corners; the long links' tubes have vertices
    only at their ends)."""
    v = np.array([mesh.vertices()[k] for k in range(mesh.num_vertices)])
    out = [v]
    for t in range(mesh.num_tris):
        tri = mesh.tri_indices(t)
        a, b, c = v[tri[0]], v[tri[1]], v[tri[2]]
        n = int(max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b)) / step) + 1
        for i in range(n + 1):
            for j in range(n + 1 - i):
                out.append((a + (b - a) * (i / n) + (c - a) * (j / n))[None, :])
    return np.concatenate(out)


def local_vertices():
    share, robots = A.robot_data_dir()
    urdf = os.path.join(robots, "ur_description", "urdf", "ur10_robot.urdf")
    model = pin.buildModelFromUrdf(urdf)
    geom = pin.buildGeomFromUrdf(model, urdf, pin.GeometryType.COLLISION, package_dirs=[share])
    data, gdata = model.createData(), pin.GeometryData(geom)
    base = model.getFrameId("base")
    local = {}
    for trial in range(5):
        q = np.random.default_rng(trial).uniform(-math.pi, math.pi, 6)
        pin.framesForwardKinematics(model, data, q)
        pin.updateGeometryPlacements(model, data, geom, gdata, q)
        to_base = data.oMf[base].inverse()
        frames = dh_frames(q)
        for i, g in enumerate(geom.geometryObjects):
            if g.name not in CARRIER:
                continue
            m = to_base * gdata.oMg[i]
            v = surface_samples(g.geometry)
            world = (m.rotation @ v.T).T + m.translation
            inv = np.linalg.inv(frames[CARRIER[g.name]])
            l = (inv[:3, :3] @ world.T).T + inv[:3, 3]
            if g.name in local and not np.allclose(local[g.name], l, atol=1e-6):
                sys.exit(f"fit_arm_capsules: {g.name} moves in its DH frame {CARRIER[g.name]}")
            local[g.name] = l
    return local


def main():
    capsules = []  # (link index, frame, a, b, radius)
    for link, (name, v) in enumerate(local_vertices().items()):
        frame = CARRIER[name]
        parts = []
        if name in HOUSINGS:
            rest = np.ones(len(v), bool)
            for x in HOUSINGS[name]:
                near = np.abs(v[:, 0] - x) < HOUSING_REACH
                rest &= ~near
                # A housing's axis is its joint's: (x, 0) along z.
                zs = v[near][:, 2]
                a, b = np.array([x, 0.0, zs.min()]), np.array([x, 0.0, zs.max()])
                parts.append((a, b, seg_dist(v[near], a, b).max()))
            parts.append(capsule_along(v[rest], 0))
        else:
            ext = v.max(0) - v.min(0)
            parts.append(capsule_along(v, int(np.argmax(ext))))
        for a, b, r in parts:
            r = math.ceil(r * 1000) / 1000 + 0.002
            # The shoulder, and the upper arm's housing round the shoulder axis, turn about their
            # own axes on the base: their height is fixed, and they are not held off the table.
            table = not (frame == 1 or (frame == 2 and abs(a[0] + A.DH_A[1]) < 1e-9))
            capsules.append((link, frame, a, b, r, table))
        # Every vertex inside the union of this link's capsules.
        mine = [c for c in capsules if c[0] == link]
        d = np.min(np.stack([seg_dist(v, c[2], c[3]) - c[4] for c in mine]), axis=0)
        if d.max() > 1e-9:
            sys.exit(f"fit_arm_capsules: {name}: a surface point {d.max():.4f} m outside its capsules")
    print(f"pub const LINK_CAPSULES: [LinkCapsule; {len(capsules)}] = [")
    for link, frame, a, b, r, table in capsules:
        f = lambda p: "[" + ", ".join(f"{x:.4f}" for x in p) + "]"
        print(f"    LinkCapsule {{ link: {link}, frame: {frame}, a: {f(a)}, b: {f(b)}, radius: {r:.3f}, table: {str(table).lower()} }},")
    print("];")


if __name__ == "__main__":
    main()
