"""The repository carries its own contracts (issue 19): docs/reference.md against the code,
and no file citing a file the repository does not have."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from shovel.config import errors
from shovel.config.errors import InvalidField
from shovel.daemon.logger import SCHEMAS
from shovel.planning.coarse.field import parse_field
from shovel.planning.coarse.planner import plan

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = ROOT / "docs" / "reference.md"
TEXT_SUFFIXES = {".py", ".md", ".toml", ".json5", ".service", ".txt", ""}


def _repo_text_files() -> list[Path]:
    skip = {".venv", ".git", "out", ".pytest_cache", "node_modules", "__pycache__"}
    out = []
    for p in ROOT.rglob("*"):
        if any(part in skip or part.endswith(".egg-info") for part in p.relative_to(ROOT).parts):
            continue
        if p.is_file() and (p.suffix in TEXT_SUFFIXES or p.name == "Makefile"):
            out.append(p)
    return out


DESIGN_NOTE = "DESIGN" + ".md"   # spelt apart: this file names it without citing it


def test_nothing_cites_the_design_note_outside_the_repository():
    offenders = [f"{p.relative_to(ROOT)}:{i + 1}" for p in _repo_text_files()
                 for i, line in enumerate(p.read_text(errors="replace").splitlines())
                 if DESIGN_NOTE in line]
    assert offenders == []


def _anchors(md: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for h in re.findall(r"^#+\s+(.*)$", md, flags=re.M):
        a = re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
        out.add(a)
    return out


def test_every_relative_link_in_the_docs_resolves():
    broken = []
    for md in [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]:
        text = md.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target) or target.startswith("mailto:"):
                continue
            path, _, anchor = target.partition("#")
            dest = md if not path else (md.parent / path)
            if not dest.exists():
                broken.append(f"{md.name}: {target}")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest.read_text()):
                broken.append(f"{md.name}: {target} (no such heading)")
    assert broken == []


def test_docs_paths_cited_from_code_exist():
    missing = set()
    for p in _repo_text_files():
        if p.suffix != ".py":
            continue
        for ref in re.findall(r"docs/[\w\-]+\.md", p.read_text(errors="replace")):
            if not (ROOT / ref).is_file():
                missing.add(f"{p.relative_to(ROOT)}: {ref}")
    assert missing == set()


def _json_blocks(md: str) -> list[str]:
    return re.findall(r"```json\n(.*?)```", md, flags=re.S)


def test_the_field_example_is_the_shipped_field_and_plans():
    block = _json_blocks(REFERENCE.read_text())[0]
    obj = json.loads(block)
    shipped = json.loads((ROOT / "config" / "fields" / "narrow-passage.json").read_text())
    assert {k: v for k, v in obj.items() if k != "description"} == \
        {k: v for k, v in shipped.items() if k != "description"}
    p = plan(parse_field(obj))
    assert p.waypoints[0].tolist() == [1, 16] and p.waypoints[-1].tolist() == [2, 44]


def test_bounds_are_all_minima_then_all_maxima():
    f2 = parse_field({"bounds": [0, 10, 5, 20], "obstacles": []})
    assert f2.bounds.tolist() == [[0, 10], [5, 20]]
    f3 = parse_field({"bounds": [0, 1, 2, 10, 11, 12], "obstacles": []})
    assert f3.bounds.tolist() == [[0, 1, 2], [10, 11, 12]]
    with pytest.raises(InvalidField, match="xmin 5 is not below xmax 0"):
        parse_field({"bounds": [5, 10, 0, 20], "obstacles": []})


def test_free_space_semantics_as_documented():
    from shovel.planning.coarse.field import first_obstacle_containing

    touching = {"bounds": [0, 0, 10, 10],
                "obstacles": [{"min": [2, 2], "max": [4, 4]}, {"min": [4, 4], "max": [6, 6]},
                              {"min": [6, 2], "max": [8, 4]}, {"min": [8, 2], "max": [9, 4]}]}
    f = parse_field(touching)
    assert first_obstacle_containing(f, np.array([4.0, 4.0])) is None    # corner to corner
    assert first_obstacle_containing(f, np.array([2.0, 3.0])) is None    # a boundary
    assert first_obstacle_containing(f, np.array([8.0, 3.0])) is not None  # a seam
    # a box of zero extent is refused (it would block nothing), with its reason
    with pytest.raises(errors.InvalidField, match="zero extent"):
        parse_field({"obstacles": [{"min": [1, 1], "max": [1, 5]}]})


def test_every_error_code_the_reference_names_exists():
    named = set(re.findall(r"`([a-z_]+)`", REFERENCE.read_text().split("### Error codes")[1]
                           .split("### JSON")[0]))
    codes = {c.code for c in vars(errors).values()
             if isinstance(c, type) and issubclass(c, errors.ShovelError)}
    daemon_codes = {"not_homed", "busy", "fault", "rejected",    # the daemon's verdicts
                    "stopped", "cancelled", "timeout", "field_changed", "superseded",
                    "not_stopped"}                              # (the command path's)
    assert named - codes - daemon_codes <= {"reason", "error", "cmd"}, named - codes


def test_log_topics_and_bus_keys_match_the_code():
    text = REFERENCE.read_text()
    topics = set(re.findall(r"`(/[a-z]+)`", text.split("The MCAP log:")[1]))
    assert set(SCHEMAS) <= topics
    keys = set(re.findall(r"`shovel/R/([a-z]+)`", text))
    from shovel.daemon import daemon as d

    src = Path(d.__file__).read_text()
    served = set(re.findall(r'"(goal|field|cmd|sim)"', src))
    assert served | {"state", "fault", "alive"} == keys


def test_the_units_table_matches_the_default_rig():
    from shovel.config.rig import load_config

    cfg = load_config()
    assert cfg.plane == ("shoulder", "z") or list(cfg.plane) == ["shoulder", "z"]
    sh, z = cfg.axes["shoulder"], cfg.axes["z"]
    assert sh.units == "deg" and z.units == "mm"
    assert round(sh.to_units(sh.counts_min)) == -90 and round(sh.to_units(sh.counts_max)) == 90
    assert round(z.to_units(z.counts_min)) == -53 and round(z.to_units(z.counts_max)) == 895


def test_plot_titles_say_units_scale_and_the_printed_edge_counts(monkeypatch, tmp_path):
    """The pictures agree with the printed summary (issue 19): the 3D title's edge count is
    the one `shovel plan` prints, a 2D turning plot says whether its axes are to scale,
    and the route is in the legend."""
    from shovel.planning.coarse import plot as plot2d
    from shovel.planning.coarse import plot3d
    from shovel.planning.coarse.field import load_field

    figs = []
    monkeypatch.setattr(plot2d, "save", lambda fig, out, dpi=None: figs.append(fig) or out)
    p = plan(load_field("narrow-passage"), radius=1.0, keep_unpruned=True)
    plot2d.plot_plan(p, tmp_path / "t.png", units=("shoulder [deg]", "z [mm]"))
    title = figs[-1]._suptitle.get_text()
    assert "x: shoulder [deg], y: z [mm]" in title and "not to scale" in title
    labels = [t.get_text() for t in figs[-1].axes[1].get_legend().get_texts()]
    assert any(t.startswith("route") for t in labels)
    square = parse_field({"bounds": [0, 0, 10, 10], "obstacles": [
        {"min": [4, 2], "max": [6, 8]}], "start": [1, 5], "goal": [9, 5]})
    p = plan(square, radius=0.5, keep_unpruned=True)
    plot2d.plot_plan(p, tmp_path / "s.png")
    assert "not to scale" not in figs[-1]._suptitle.get_text()
    assert all(ax.get_aspect() == 1.0 for ax in figs[-1].axes)

    seen = {}
    monkeypatch.setattr(plot3d, "plot_field_3d", lambda *a, **kw: seen.update(kw))
    p3 = plan(load_field("truck-3d"), edge_spacing=float("inf"))
    plot3d.plot_plan_3d(p3, tmp_path / "3d.png")
    assert f"{p3.edges} edges, {p3.edges_pruned} pruned" in seen["title"]
