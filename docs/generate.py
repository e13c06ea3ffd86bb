"""Write the docs pages that are generated from code: the one place such pages come from.

- ``docs/schema.md``: the CHID HDF5 file, field by field (:data:`chid.schema.FIELDS`, the root
  attributes);
- ``docs/scene-files.md``: the benchmark scene file, field by field
  (:data:`policy.task.scenes_file.FIELDS`).

Each page is made by a function of :data:`PAGES` from the table that the code itself validates
against, so a page cannot drift from the code once regenerated. ``--check`` writes nothing: it
exits 1 naming every page whose file differs from what the code gives (tests/test_docs.py runs
it), and 0 when all are current.

Run:  python docs/generate.py [--check] [--docs DIR]
"""
from __future__ import annotations

import argparse
import sys
import textwrap
from pathlib import Path

DOCS = Path(__file__).resolve().parent
GENERATED = "Generated from {source} by `python docs/generate.py`: edit the table there, not here."


def paragraph(text: str) -> str:
    """``text`` wrapped at 96 columns, as the hand-written pages are."""
    return textwrap.fill(text, 96, break_long_words=False, break_on_hyphens=False)


def schema_page() -> str:
    """docs/schema.md: the datasets and the root attributes of a CHID file."""
    from chid.schema import SCHEMA_VERSION, root_attrs_markdown, schema_markdown

    return (f"# CHID schema version {SCHEMA_VERSION}\n\n"
            f"{paragraph(GENERATED.format(source='`chid.schema.FIELDS` and `ROOT_ATTR_DOCS`'))}\n\n"
            f"## Datasets\n\n{schema_markdown()}\n"
            f"## Root attributes\n\n{root_attrs_markdown()}")


def scene_files_page() -> str:
    """docs/scene-files.md: what a benchmark scene file is, then its fields."""
    from policy.task.scenes_file import FORMAT, VERSION, fields_markdown

    what = paragraph(
        "A scene file is a JSON file of fixed arrangements of objects on the table: the benchmark "
        "scenes that `policy-eval --scenes FILE` plays, in the file's order, instead of seeded "
        "scenes, and that `policy-eval --save-scenes FILE` writes from a run's episodes. Seeded "
        "scenes follow chid's sampler and packing; a scene file pins the arrangement itself, so "
        "that methods are compared on identical scenes. Each object is a kind of a catalogue, a "
        "per-axis size factor, a colour and a pose (x, y, yaw) on the table, and the episode "
        "places the objects there and lets them settle; a scene that `--save-scenes` wrote also "
        "holds each object's settled pose (`rest`), and its episode starts exactly there, as the "
        "seeded episode did. The file is read with `json.loads` only, "
        "so loading one never runs code, and `policy-eval` checks the whole file against the "
        "table below before any episode runs. The package ships a sample, "
        "`policy/task/scenes/sample.json` (`policy.task.scenes_file.SAMPLE`); "
        "[policy.md](policy.md#benchmark-scene-files) tells how the protocol uses scene files.")
    return (
        f"# Scene files\n\n{what}\n\n"
        f"## Fields: format `{FORMAT}` version {VERSION}\n\n"
        f"{paragraph(GENERATED.format(source='`policy.task.scenes_file.FIELDS`'))}\n\n"
        f"{fields_markdown()}")


# file name under docs/ -> the function that makes its text
PAGES = {"schema.md": schema_page, "scene-files.md": scene_files_page}


def stale_pages(docs: Path = DOCS) -> list[str]:
    """The names of the pages under ``docs`` whose file is missing or differs from the code's."""
    return [name for name, page in PAGES.items()
            if not (docs / name).is_file() or (docs / name).read_text() != page()]


def shown(path: Path) -> Path:
    """``path`` relative to the working folder when it lies inside it, as given otherwise."""
    try:
        return path.resolve().relative_to(Path.cwd())
    except ValueError:
        return path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true",
                   help="write nothing; exit 1 naming each page that is not what the code gives")
    p.add_argument("--docs", type=Path, default=DOCS, help="the docs folder (default: this one)")
    args = p.parse_args(argv)
    stale = stale_pages(args.docs)
    if args.check:
        for name in stale:
            print(f"{shown(args.docs / name)} is stale: run python docs/generate.py",
                  file=sys.stderr)
        return 1 if stale else 0
    from chid.files import write_text

    for name in stale:
        write_text(args.docs / name, PAGES[name]())
        print(f"wrote {shown(args.docs / name)}")
    print(f"{len(PAGES) - len(stale)} of {len(PAGES)} pages were current")
    return 0


if __name__ == "__main__":
    sys.exit(main())
