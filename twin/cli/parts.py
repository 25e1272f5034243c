"""``twin parts``: the part catalog: ``add`` a CAD mesh as a part class, ``check`` it in the cell, ``list``,
``remove``."""

from __future__ import annotations

import argparse
from pathlib import Path

from twin.cli.args import add_parts_dir_flag, random_seed, whole_number


def cmd_add(args: argparse.Namespace) -> dict:
    from twin.parts.add import AddOptions, add_part
    from twin.parts.materials import parse_colour
    from twin.scene.catalog import parts_dir

    try:
        colour = parse_colour(args.color) if args.color else None
    except ValueError as exc:
        from twin.errors import ConfigError

        raise ConfigError(str(exc)) from None
    options = AddOptions(
        units=args.units,
        material=args.material,
        density=args.density,
        colour=colour,
        texture=args.texture,
        max_triangles=args.max_triangles,
        label=args.label,
        force=args.force,
    )
    report = add_part(args.mesh, args.name, options, parts_dir())
    return {"command": "parts add", **report.to_dict()}


def text_add(summary: dict) -> str:
    e = summary["entry"]
    size = " x ".join(f"{s * 1000:.1f}" for s in e["size"])
    guessed = " (guessed from its size; give --units to set it)" if summary["units_guessed"] else ""
    lines = [
        f"added {summary['name']!r} to {summary['folder']}",
        f"  units: {summary['units']}{guessed}",
        f"  repairs: {', '.join(summary['repairs']) or 'none needed'}",
        f"  size {size} mm, mass {e['mass'] * 1000:.1f} g ({e['material']}, {e['density']:g} kg/m^3)",
        f"  visual {summary['triangles_visual']} of {summary['triangles_in']} triangles; collision "
        f"{summary['collision']['pieces']} convex pieces ({summary['collision']['method']})",
        f"  grasp width {e['grasp_width'] * 1000:.1f} mm: "
        + ("graspable" if e["graspable"] else f"NOT graspable: {e['grasp_note']}"),
        f"next: twin parts check {summary['name']}",
    ]
    return "\n".join(lines)


def cmd_list(args: argparse.Namespace) -> dict:
    from twin.scene.catalog import active_catalog

    catalog = active_catalog()
    parts = []
    for name in catalog:
        info = catalog.info(name)
        parts.append(
            {
                "class_id": info.class_id,
                "name": name,
                "label": info.label,
                "shipped": info.shipped,
                "mass_g": round(info.mass * 1000, 1),
                "size_mm": [round(s * 1000, 1) for s in info.size],
                "graspable": info.graspable,
                "mjcf": str(info.mjcf),
            }
        )
    return {"command": "parts list", "parts_dir": str(catalog.user_dir), "parts": parts}


def text_list(summary: dict) -> str:
    lines = [f"parts folder: {summary['parts_dir']}", "id  name              mass [g]  size [mm]            source"]
    for p in summary["parts"]:
        size = "x".join(f"{s:.0f}" for s in p["size_mm"])
        src = "shipped" if p["shipped"] else "user" + ("" if p["graspable"] else " (not graspable)")
        lines.append(f"{p['class_id']:<3d} {p['name']:<17s} {p['mass_g']:>8.1f}  {size:<20s} {src}")
    return "\n".join(lines)


def cmd_remove(args: argparse.Namespace) -> dict:
    from twin.parts.add import remove_part
    from twin.scene.catalog import parts_dir

    remove_part(args.name, parts_dir())
    return {"command": "parts remove", "name": args.name, "parts_dir": str(parts_dir())}


def cmd_check(args: argparse.Namespace) -> dict:
    from twin.parts.check import check_part
    from twin.scene.catalog import check_class

    report = check_part(check_class(args.name), drops=args.drops, seed=args.seed, out=args.out)
    return {"command": "parts check", **report.to_dict(), "out": str(args.out) if args.out else None}


def text_check(summary: dict) -> str:
    d, g = summary["drops"], summary["grasp"]
    lines = [
        f"{summary['name']}: {'PASSED' if summary['passed'] else 'FAILED'}",
        f"  drops: {d['at_rest']}/{d['trials']} at rest, jitter <= {d['jitter_mm_max']} mm, "
        f"penetration <= {d['penetration_mm_max']} mm, {d['rest_pose_share'] or 0:.0%} in the rest pose",
    ]
    if g["graspable"]:
        lines.append(f"  grasp and hold: {g['held']}/{g['trials']} held, slip <= {g['slip_mm_max']} mm")
    else:
        lines.append(f"  not graspable: {g['note']}")
    if summary.get("out"):
        lines.append(f"  report: {summary['out']}/report.md")
    return "\n".join(lines)


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``twin parts`` and its ``add``, ``check``, ``list`` and ``remove`` subcommands."""
    p = subparsers.add_parser(
        "parts",
        help="the part catalog: add a CAD mesh as a part class, check it in the cell, list, remove",
        description="The part catalog: the six shipped classes plus the user's parts (in --parts-dir, else "
        "$TWIN_PARTS_DIR, else ~/.local/share/twin/parts). 'add' turns a mesh into a part class (repair, units, "
        "rest pose, simplified visual, CoACD collision, mass and inertia, grasp); every command that takes "
        "classes then knows it.",
    )
    sub = p.add_subparsers(dest="parts_command", metavar="{add,check,list,remove}", required=True)

    a = sub.add_parser("add", help="add a mesh (STL, OBJ, PLY, glTF, ...) as a part class")
    a.add_argument("mesh", type=Path, help="the mesh file")
    a.add_argument("--name", required=True, help="class name: a-z, 0-9, '_' (e.g. hex_nut)")
    a.add_argument("--label", help="readable name for reports and viewers (default: the name)")
    a.add_argument("--units", default="auto", help="the file's unit: auto (from the size; default), m, mm, cm, in")
    from twin.parts.materials import DEFAULT_MATERIAL, PART_MATERIALS

    a.add_argument(
        "--material",
        default=DEFAULT_MATERIAL,
        help=f"density, friction and colour from the table: {', '.join(PART_MATERIALS)} (default {DEFAULT_MATERIAL})",
    )
    a.add_argument("--density", type=float, help="density [kg/m^3] instead of the material's")
    a.add_argument("--color", help="colour #RRGGBB or R,G,B in 0..1 instead of the material's")
    a.add_argument("--texture", type=Path, help="PNG texture (the mesh needs UV coordinates: OBJ or glTF)")
    a.add_argument(
        "--max-triangles", type=whole_number, default=8000, help="triangle budget of the visual mesh (default 8000)"
    )
    a.add_argument("--force", action="store_true", help="replace a user part of the same name")
    add_parts_dir_flag(a)
    a.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    a.set_defaults(func=cmd_add, summary_text=text_add)

    c = sub.add_parser("check", help="drop it, grasp and hold it, render it; a one-page report")
    c.add_argument("name", help="the part class")
    c.add_argument("--drops", type=whole_number, default=20, help="number of drops (default 20)")
    c.add_argument("--seed", type=random_seed, default=0, help="seed of the first drop (default 0)")
    c.add_argument("--out", type=Path, help="write report.md and picture.png into this folder")
    add_parts_dir_flag(c)
    c.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    c.set_defaults(func=cmd_check, summary_text=text_check)

    ls = sub.add_parser("list", help="the catalog: class ids, names, sizes")
    add_parts_dir_flag(ls)
    ls.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    ls.set_defaults(func=cmd_list, summary_text=text_list)

    r = sub.add_parser("remove", help="take a user part out of the catalog")
    r.add_argument("name", help="the user part class")
    add_parts_dir_flag(r)
    r.add_argument("--json", type=Path, metavar="FILE", help="write a machine-readable summary here (- : stdout)")
    r.set_defaults(func=cmd_remove)
