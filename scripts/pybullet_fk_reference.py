#!/usr/bin/env python3
"""Reference forward kinematics of the bundled humanoid from pybullet (the peer), stored as a fixture.

Loads fixtures/humanoid.urdf exactly as pybullet's DeepMimic environment does (globalScaling 0.25),
draws random poses (root position and orientation, random unit quaternions for the spherical joints,
hinge angles within their limits), sets them with resetBasePositionAndOrientation /
resetJointState(MultiDof), and records every link's URDF frame (getLinkState(...)[4:6] with
computeForwardKinematics) as fixtures/reference/pybullet_fk.json. The Rust test
`crates/kinematics/tests/fk_pybullet.rs` compares mneme's FK against it.

    .venv-peers/bin/python scripts/pybullet_fk_reference.py [--poses 300] [--seed 7]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import random

import pybullet as p

ROOT = pathlib.Path(__file__).resolve().parent.parent


def random_quat_wxyz(rng: random.Random) -> list[float]:
    # Uniform on SO(3) (Shoemake).
    u1, u2, u3 = rng.random(), rng.random(), rng.random()
    x = math.sqrt(1 - u1) * math.sin(2 * math.pi * u2)
    y = math.sqrt(1 - u1) * math.cos(2 * math.pi * u2)
    z = math.sqrt(u1) * math.sin(2 * math.pi * u3)
    w = math.sqrt(u1) * math.cos(2 * math.pi * u3)
    return [w, x, y, z]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--poses", type=int, default=300)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=pathlib.Path, default=ROOT / "fixtures/reference/pybullet_fk.json")
    args = ap.parse_args()

    # pybullet's parser stops at the NUL byte the file ends with; give it the same bytes as shipped.
    urdf = ROOT / "fixtures/humanoid.urdf"
    p.connect(p.DIRECT)
    body = p.loadURDF(str(urdf), globalScaling=0.25, useFixedBase=False,
                      flags=p.URDF_MAINTAIN_LINK_ORDER)
    joints = []
    for j in range(p.getNumJoints(body)):
        info = p.getJointInfo(body, j)
        joints.append({
            "index": j,
            "name": info[1].decode(),
            "type": info[2],
            "link": info[12].decode(),
            "lower": info[8],
            "upper": info[9],
        })
    base_name = p.getBodyInfo(body)[0].decode()
    rng = random.Random(args.seed)
    poses = []
    for _ in range(args.poses):
        root_pos = [rng.uniform(-1, 1) for _ in range(3)]
        root_q = random_quat_wxyz(rng)
        p.resetBasePositionAndOrientation(body, root_pos, root_q[1:] + root_q[:1])
        values = {}
        for j in joints:
            if j["type"] == p.JOINT_SPHERICAL:
                q = random_quat_wxyz(rng)
                p.resetJointStateMultiDof(body, j["index"], targetValue=q[1:] + q[:1])
                values[j["name"]] = q
            elif j["type"] == p.JOINT_REVOLUTE:
                v = rng.uniform(j["lower"], j["upper"])
                p.resetJointState(body, j["index"], v)
                values[j["name"]] = [v]
        links = {}
        pos, orn = p.getBasePositionAndOrientation(body)
        links[base_name] = {"position": list(pos), "quaternion_wxyz": [orn[3], orn[0], orn[1], orn[2]]}
        for j in joints:
            st = p.getLinkState(body, j["index"], computeForwardKinematics=True)
            pos, orn = st[4], st[5]
            links[j["link"]] = {"position": list(pos), "quaternion_wxyz": [orn[3], orn[0], orn[1], orn[2]]}
        poses.append({"root_position": root_pos, "root_quaternion_wxyz": root_q, "joints": values, "links": links})
    args.out.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "generator": "scripts/pybullet_fk_reference.py",
        "peer": f"pybullet {p.getAPIVersion()} (PyPI pybullet==3.2.7)",
        "urdf": "fixtures/humanoid.urdf",
        "global_scaling": 0.25,
        "seed": args.seed,
        "poses": poses,
    }
    args.out.write_text(json.dumps(doc, indent=None, separators=(",", ":")) + "\n")
    print(f"wrote {len(poses)} poses x {len(poses[0]['links'])} links to {args.out}")


if __name__ == "__main__":
    main()
