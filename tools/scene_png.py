#!/usr/bin/env python3
"""Draw a log's Foxglove scene as a PNG, from the decoded scene primitives (for docs/foxglove.md).

    .venv/bin/python tools/scene_png.py LOG.mcap OUT.png [--at 0.6]

`--at` picks the /scene message at that fraction of the MOVING part of the run (default 0.6).
The scene is decoded as any Foxglove user's tool would: protobuf classes built from the
FileDescriptorSet stored in the file (the `protobuf` package, in the test extra), no rtcontrol code.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory  # noqa: E402
from matplotlib.patches import Circle, FancyArrow  # noqa: E402
from mcap.reader import make_reader  # noqa: E402


def _class(data: bytes, name: str):  # type: ignore[no-untyped-def]
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(data).file:
        pool.Add(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))


def _rgba(c) -> tuple[float, float, float, float]:  # type: ignore[no-untyped-def]
    return (c.r, c.g, c.b, c.a)


def draw_entity(ax, e, label: str | None = None, style: str = "-") -> None:  # type: ignore[no-untyped-def]
    first = True
    for ln in e.lines:
        pts = [(p.x, p.y) for p in ln.points]
        segs: list[list[tuple[float, float]]]
        if ln.type == 2:            # LINE_LIST: pairs
            segs = [pts[i:i + 2] for i in range(0, len(pts) - 1, 2)]
        elif ln.type == 1:          # LINE_LOOP
            segs = [pts + pts[:1]]
        else:                       # LINE_STRIP
            segs = [pts]
        width = max(0.6, ln.thickness * 250)
        for s in segs:
            xs, ys = zip(*s, strict=True)
            ax.plot(xs, ys, style, color=_rgba(ln.color), lw=width, solid_capstyle="round",
                    label=label if first else None)
            first = False
    for sp in e.spheres:
        ax.add_patch(Circle((sp.pose.position.x, sp.pose.position.y), sp.size.x / 2, color=_rgba(sp.color)))
    for cy in e.cylinders:
        ax.add_patch(Circle((cy.pose.position.x, cy.pose.position.y), cy.size.x / 2, color=_rgba(cy.color)))
    for ar in e.arrows:
        o = ar.pose.orientation
        yaw = math.atan2(2 * (o.w * o.z + o.x * o.y), 1 - 2 * (o.y ** 2 + o.z ** 2))
        length = ar.shaft_length + ar.head_length
        ax.add_patch(FancyArrow(ar.pose.position.x, ar.pose.position.y, length * math.cos(yaw),
                                length * math.sin(yaw), width=ar.shaft_diameter, head_width=ar.head_diameter,
                                head_length=ar.head_length, length_includes_head=True, color=_rgba(ar.color)))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("out")
    p.add_argument("--at", type=float, default=0.6, help="fraction of the MOVING part (default 0.6)")
    args = p.parse_args(argv)
    with open(args.log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None:
            print("scene_png: the log has no summary (cut short?)", file=sys.stderr)
            return 1
        scenes, paths, moving = [], [], []
        cls = None
        for schema, channel, msg in reader.iter_messages(topics=["/scene", "/scene/path", "/status"]):
            if channel.topic == "/status":
                if json.loads(msg.data)["state"] == "MOVING":
                    moving.append(msg.log_time)
                continue
            if cls is None:
                cls = _class(schema.data, schema.name)
            (scenes if channel.topic == "/scene" else paths).append((msg.log_time, cls.FromString(msg.data)))
    if not scenes:
        print("scene_png: no /scene channel in the log (add one with `rtcontrol replay LOG --scene OUT`)",
              file=sys.stderr)
        return 1
    if moving:
        t = moving[0] + args.at * (moving[-1] - moving[0])
    else:
        t = scenes[-1][0]
    t_scene, scene = min(scenes, key=lambda s: abs(s[0] - t))
    path = [u for tp, u in paths if tp <= t_scene]
    fig, ax = plt.subplots(figsize=(7, 7), dpi=110)
    labels = {"frame": "frame, drive axes, workspace box", "estimate": "estimate (arms from IK)",
              "truth": "true pose (emulator)", "reference": "reference pose", "path": "reference path"}
    if path:
        for e in path[-1].entities:
            draw_entity(ax, e, labels.get(e.id))
    for eid in ("frame", "estimate", "reference", "truth"):     # truth dashed on top: they coincide
        for e in scene.entities:
            if e.id == eid:
                draw_entity(ax, e, labels.get(eid), "--" if eid == "truth" else "-")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(f"/scene, {(t_scene - scenes[0][0]) / 1e9:.2f} s into the log")
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out)
    print(f"scene_png: {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
