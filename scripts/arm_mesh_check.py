#!/usr/bin/env python3
"""The arm check against the UR10's own collision meshes.

For every executed trial of a study (every `execute` node), places the URDF collision meshes of
`ur_description` (PyPI `example-robot-data`) at each recorded joint state by pinocchio's forward
kinematics and tests them against the scene's obstacles and its table (every link but the base
and the shoulder, which stand on it) with coal (FCL's successor); the gripper is the audit's
capsule (radius 4 cm, flange to TCP), which no URDF holds. It then compares with npf's verdicts,
per trial and per state: a trial npf's audit calls free of contact (`link_collision` and
`gripper_collision` 0) must have no state in which a mesh touches, and every state in which one
touches must be among the trial's `contact_states`. Exit 1 when either fails.

Independent of npf's kinematics too: pinocchio's tool0 is checked against the DH forward
kinematics written out here (the URDF's `base` frame is the DH base; `base_link` is it turned
by π about z).

    pip install pin example-robot-data
    python3 scripts/arm_mesh_check.py --study ci [--npf target/release/npf] [--store DIR]
"""

import argparse
import json
import math
import os
import re
import subprocess
import sys

import numpy as np

try:
    import coal
    import pinocchio as pin
except ImportError as e:  # the check needs both
    sys.exit(f"arm_mesh_check: {e}; run `pip install pin example-robot-data`")

GRIPPER_RADIUS = 0.04
DH_D = [0.1273, 0.0, 0.0, 0.163941, 0.1157, 0.0922]
DH_A = [0.0, -0.612, -0.5723, 0.0, 0.0, 0.0]
DH_ALPHA = [math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0]


def dh_fk(q):
    t = np.eye(4)
    for i in range(6):
        ct, st = math.cos(q[i]), math.sin(q[i])
        ca, sa = math.cos(DH_ALPHA[i]), math.sin(DH_ALPHA[i])
        t = t @ np.array(
            [
                [ct, -st * ca, st * sa, DH_A[i] * ct],
                [st, ct * ca, -ct * sa, DH_A[i] * st],
                [0, sa, ca, DH_D[i]],
                [0, 0, 0, 1],
            ]
        )
    return t


def robot_data_dir():
    import cmeel  # installed with example-robot-data

    for root in [os.path.join(p, "cmeel.prefix", "share") for p in sys.path] + ["/usr/share"]:
        d = os.path.join(root, "example-robot-data", "robots")
        if os.path.isdir(d):
            return os.path.dirname(os.path.dirname(d)), d
    sys.exit("arm_mesh_check: example-robot-data's robots folder not found")


def parse_scene(path):
    """The objects of a scene file (the subset of its schema the bundled scenes use)."""
    text = open(path).read()
    text = re.sub(r"//[^\n]*", "", text)
    num = r"-?[0-9.]+(?:e-?[0-9]+)?"
    vec = lambda s: [float(v) for v in re.findall(num, s)]
    robot = re.search(r"robot:\s*\(([^)]*)\)", text).group(1)
    rpos = vec(re.search(r"position:\s*\[([^\]]*)\]", robot).group(1))
    ryaw = re.search(r"yaw_deg:\s*(" + num + ")", robot)
    objects = []
    for m in re.finditer(r"\(name:\s*\"([^\"]+)\",\s*role:\s*(\w+),\s*shape:\s*(\w+)\(([^)]*)\)([^\n]*)", text):
        name, role, kind, args, rest = m.groups()
        pos = vec(re.search(r"position:\s*\[([^\]]*)\]", rest).group(1))
        yaw = re.search(r"yaw_deg:\s*(" + num + ")", rest)
        fields = dict(re.findall(r"(\w+):\s*(\[[^\]]*\]|\"[^\"]*\"|" + num + ")", args))
        objects.append(
            dict(name=name, role=role, kind=kind, fields=fields, position=pos, yaw=float(yaw.group(1)) if yaw else 0.0)
        )
    table = re.search(r"table:\s*\(([^)]*)\)", text).group(1)
    thickness = re.search(r"thickness:\s*(" + num + ")", table)
    table = dict(
        size=vec(re.search(r"size:\s*\[([^\]]*)\]", table).group(1)),
        center=vec(re.search(r"center:\s*\[([^\]]*)\]", table).group(1)),
        thickness=float(thickness.group(1)) if thickness else 0.05,
    )
    return dict(robot=(rpos, float(ryaw.group(1)) if ryaw else 0.0), objects=objects, table=table)


def table_shape(scene):
    """The table as a box whose top face is z = 0."""
    t = scene["table"]
    pose = pin.SE3(np.eye(3), np.array([t["center"][0], t["center"][1], -t["thickness"] / 2]))
    return ("table", coal.Box(t["size"][0], t["size"][1], t["thickness"]), pose)


def on_the_table(name):
    """The base and the shoulder stand on the table: they are not tested against it."""
    return name.startswith("base_link") or name.startswith("shoulder_link")


def yaw_pose(pos, yaw_deg):
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return pin.SE3(np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]), np.array(pos, dtype=float))


def obstacle_shapes(scene, scene_dir):
    out = []
    for o in scene["objects"]:
        if o["role"] != "Obstacle":
            continue
        f = o["fields"]
        if o["kind"] == "Box":
            shape = coal.Box(*[float(v) for v in re.findall(r"-?[0-9.]+", f["size"])])
        elif o["kind"] == "Cylinder":
            shape = coal.Cylinder(float(f["radius"]), float(f["height"]))
        elif o["kind"] == "Sphere":
            shape = coal.Sphere(float(f["radius"]))
        elif o["kind"] == "Mesh":
            mesh = os.path.join(scene_dir, "meshes", f["path"].strip('"'))
            scale = float(f.get("scale", 1.0))
            shape = coal.MeshLoader().load(mesh, np.array([scale] * 3))
        else:
            sys.exit(f"arm_mesh_check: {o['name']}: shape {o['kind']} not handled")
        out.append((o["name"], shape, yaw_pose(o["position"], o["yaw"])))
    return out


def npf(npf_bin, *args):
    r = subprocess.run([npf_bin, *args], capture_output=True, text=True)
    if r.returncode != 0:
        sys.exit(f"arm_mesh_check: npf {' '.join(args)}: {r.stderr.strip()}")
    return r.stdout


def node_files(npf_bin, node, store):
    out = npf(npf_bin, "show", node, "--path", *store)
    return dict(line.split()[:2] for line in out.splitlines() if len(line.split()) == 2)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--study", required=True)
    ap.add_argument("--npf", default="target/release/npf")
    ap.add_argument("--scenes", default="scenes")
    ap.add_argument("--store", help="the artifact store (default: npf's)")
    args = ap.parse_args()
    store = ["--store", args.store] if args.store else []

    share, robots = robot_data_dir()
    urdf = os.path.join(robots, "ur_description", "urdf", "ur10_robot.urdf")
    model = pin.buildModelFromUrdf(urdf)
    geom = pin.buildGeomFromUrdf(model, urdf, pin.GeometryType.COLLISION, package_dirs=[share])
    data, gdata = model.createData(), pin.GeometryData(geom)
    base_id, tool_id = model.getFrameId("base"), model.getFrameId("tool0")

    # Pinocchio's tool0 in the DH base equals the DH flange, or nothing below means anything.
    rng = np.random.default_rng(0)
    for _ in range(100):
        q = rng.uniform(-math.pi, math.pi, 6)
        pin.framesForwardKinematics(model, data, q)
        t = (data.oMf[base_id].inverse() * data.oMf[tool_id]).homogeneous
        if not np.allclose(t, dh_fk(q), atol=1e-6):
            sys.exit(f"arm_mesh_check: the URDF's tool0 and the DH flange differ at q = {q}")

    status = [json.loads(l) for l in npf(args.npf, "status", args.study, "--json", *store).splitlines() if l.strip()]
    executed = [s["name"] for s in status if s.get("stage") == "execute"]
    audits = {s["name"]: s for s in status if s.get("stage") == "audit"}
    request = coal.CollisionRequest()
    failures, trials, states, touching = [], 0, 0, 0
    for node in executed:
        if not any(s["name"] == node and s["state"] == "cached" for s in status):
            sys.exit(f"arm_mesh_check: {node} is not in the store; run `npf run {args.study}` first")
        audit = node.replace("exec_", "audit_", 1)
        if audit not in audits:
            continue
        scene_name = re.search(r"scene=([^,\]]+)", node).group(1)
        scene = parse_scene(os.path.join(args.scenes, scene_name + ".ron"))
        obstacles = obstacle_shapes(scene, args.scenes)
        table = table_shape(scene)
        gripper = coal.Capsule(GRIPPER_RADIUS, 0.15)
        rpos, ryaw = scene["robot"]
        world_from_dh = yaw_pose(rpos, ryaw)
        ex = json.load(open(node_files(args.npf, node, store)["executed.json"]))
        au = json.load(open(node_files(args.npf, audit, store)["audit.json"]))
        verdict = {t["start_id"]: t for t in au["trials"]}
        for trial in ex["trials"]:
            if trial.get("refused"):
                continue
            trials += 1
            v = verdict[trial["start_id"]]
            npf_clear = v.get("link_collision") == 0.0 and v.get("gripper_collision") == 0.0
            npf_contact = set()
            for a, b in v.get("contact_states", []):
                npf_contact.update(range(a, b))
            hit_states, missed = 0, []
            for k, q in enumerate(trial["joints"]):
                q = np.array(q)
                pin.framesForwardKinematics(model, data, q)
                pin.updateGeometryPlacements(model, data, geom, gdata, q)
                world_from_pin = world_from_dh * data.oMf[base_id].inverse()
                bodies = [
                    (geom.geometryObjects[i].name, geom.geometryObjects[i].geometry, world_from_pin * gdata.oMg[i])
                    for i in range(len(geom.geometryObjects))
                ]
                tool = world_from_pin * data.oMf[tool_id]
                bodies.append(("gripper", gripper, tool * pin.SE3(np.eye(3), np.array([0, 0, 0.075]))))
                states += 1
                hit = False
                for bname, bshape, bpose in bodies:
                    against = obstacles if on_the_table(bname) else obstacles + [table]
                    for oname, oshape, opose in against:
                        result = coal.CollisionResult()
                        if coal.collide(bshape, bpose, oshape, opose, request, result) > 0:
                            hit = True
                if hit:
                    hit_states += 1
                    if k not in npf_contact:
                        missed.append(k)
            touching += hit_states
            if npf_clear and hit_states:
                failures.append(f"{node} start {trial['start_id']}: npf calls it free of contact, the meshes touch in {hit_states} of {len(trial['joints'])} states")
            if missed:
                failures.append(f"{node} start {trial['start_id']}: the meshes touch in {len(missed)} states npf calls clear (first: state {missed[0]})")
            print(f"{node} start {trial['start_id']}: npf {'clear' if npf_clear else 'contact'}, meshes touch in {hit_states}/{len(trial['joints'])} states")
    for f in failures:
        print("FAIL:", f)
    print(f"arm_mesh_check {args.study}: {trials} executed trials, {states} joint states, {touching} with a mesh in contact; {len(failures)} failures (trials or states npf calls clear that are not)")
    sys.exit(1 if failures else 0)


if __name__ == "__main__":
    main()
