#!/usr/bin/env python3
"""Derive fixtures/humanoid_revolute.urdf: the bundled humanoid with only revolute joints.

Pinocchio (the FK peer) cannot read pybullet's non-standard `spherical` joints, so each spherical
joint becomes three revolute joints about z, y and x chained through two massless links (a ZYX
ball); fixed and revolute joints are kept. Lengths are converted to metres (x 0.25, as pybullet's
globalScaling = 0.25), so both mneme and pinocchio load the result with scale 1.

    python3 scripts/make_revolute_humanoid.py
"""
from __future__ import annotations

import pathlib
import xml.etree.ElementTree as ET

ROOT = pathlib.Path(__file__).resolve().parent.parent
SCALE = 0.25


def scaled(text: str, factor: float) -> str:
    return " ".join(f"{float(v) * factor:.9g}" for v in text.split())


def main() -> None:
    raw = (ROOT / "fixtures/humanoid.urdf").read_bytes().rstrip(b"\0").decode()
    robot = ET.fromstring(raw)
    out = ET.Element("robot", name="humanoid_revolute")
    for link in robot.findall("link"):
        new = ET.SubElement(out, "link", name=link.get("name"))
        inertial = link.find("inertial")
        if inertial is not None:
            i = ET.SubElement(new, "inertial")
            o = inertial.find("origin")
            ET.SubElement(i, "origin", rpy=o.get("rpy").strip(), xyz=scaled(o.get("xyz"), SCALE))
            ET.SubElement(i, "mass", value=inertial.find("mass").get("value").strip())
            ia = {k: f"{float(v) * SCALE * SCALE:.9g}" for k, v in inertial.find("inertia").attrib.items()}
            ET.SubElement(i, "inertia", **ia)
    for joint in robot.findall("joint"):
        name, kind = joint.get("name"), joint.get("type")
        parent, child = joint.find("parent").get("link"), joint.find("child").get("link")
        o = joint.find("origin")
        origin = {"rpy": o.get("rpy").strip(), "xyz": scaled(o.get("xyz"), SCALE)}
        if kind == "spherical":
            chain = [parent, f"{name}_z_link", f"{name}_y_link", child]
            for k, axis in enumerate(["0 0 1", "0 1 0", "1 0 0"]):
                if k < 2:
                    link = ET.SubElement(out, "link", name=chain[k + 1])
                    i = ET.SubElement(link, "inertial")
                    ET.SubElement(i, "origin", rpy="0 0 0", xyz="0 0 0")
                    ET.SubElement(i, "mass", value="0.001")
                    ET.SubElement(i, "inertia", ixx="1e-6", ixy="0", ixz="0", iyy="1e-6", iyz="0", izz="1e-6")
                j = ET.SubElement(out, "joint", name=f"{name}_{'zyx'[k]}", type="revolute")
                ET.SubElement(j, "parent", link=chain[k])
                ET.SubElement(j, "child", link=chain[k + 1])
                ET.SubElement(j, "origin", **(origin if k == 0 else {"rpy": "0 0 0", "xyz": "0 0 0"}))
                ET.SubElement(j, "axis", xyz=axis)
                ET.SubElement(j, "limit", lower="-3.14159", upper="3.14159", effort="1000", velocity="10")
        else:
            j = ET.SubElement(out, "joint", name=name, type=kind)
            ET.SubElement(j, "parent", link=parent)
            ET.SubElement(j, "child", link=child)
            ET.SubElement(j, "origin", **origin)
            if kind == "revolute":
                ET.SubElement(j, "axis", xyz=joint.find("axis").get("xyz").strip())
                lim = joint.find("limit")
                ET.SubElement(j, "limit", lower=lim.get("lower"), upper=lim.get("upper"), effort="1000", velocity="10")
    ET.indent(out)
    path = ROOT / "fixtures/humanoid_revolute.urdf"
    path.write_text(ET.tostring(out, encoding="unicode") + "\n")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
