"""Output paths, checked before the work that fills them.

A command that writes a file (``--plot``, ``--out``, ``log plot OUT``) checks its path
first, so that a path that cannot be written fails at once with ``output_error`` (exit 2,
docs/reference.md § Exit codes) instead of after minutes of work. Folders are never created
behind the user's back: a file's folder must exist; a command whose output *is* a folder
(``study --out DIR``) creates that folder and says so.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

from shovel.config.errors import OutputError

#: the picture formats matplotlib's Agg, PDF, SVG and PS back ends write
PICTURE_SUFFIXES = (".png", ".pdf", ".svg", ".svgz", ".jpg", ".jpeg", ".tif", ".tiff",
                    ".webp", ".eps", ".ps", ".pgf", ".raw", ".rgba")


def _probe(folder: Path, what: str, shown: Path) -> None:
    """Fail unless a file can be created in ``folder`` (tried: permissions, a read-only
    file system, /proc)."""
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".shovel-probe-"):
            pass
    except OSError as e:
        raise OutputError(f"{what} {shown}: cannot write in {folder}/: "
                          f"{e.strerror or e}") from None


def output_file(value: str | os.PathLike, what: str, suffixes: tuple[str, ...] = (),
                default_suffix: str | None = None) -> Path:
    """The path a file output will have, checked: its folder exists and is writable, it is
    not a folder itself; with ``suffixes`` its ending is one of them, and a name without one
    gets ``default_suffix`` (as matplotlib does: ``--plot noext`` writes ``noext.png``).

    ``what`` names the option in the message (e.g. ``"--plot"``). Raises
    :class:`~shovel.config.errors.OutputError`.
    """
    p = Path(value)
    if not str(value) or p.name in ("", ".", ".."):
        raise OutputError(f"{what} {value!r}: not a file name")
    if p.is_dir():
        raise OutputError(f"{what} {p}: is a folder; give a file name")
    if default_suffix is not None and not p.suffix:
        p = p.with_name(p.name + default_suffix)
        if p.is_dir():
            raise OutputError(f"{what} {p}: is a folder; give a file name")
    if suffixes and p.suffix.lower() not in suffixes:
        raise OutputError(f"{what} {p}: unknown format {p.suffix!r} (use one of "
                          f"{', '.join(s.lstrip('.') for s in suffixes[:4])}"
                          f"{', ...' if len(suffixes) > 4 else ''})")
    folder = p.parent
    if not folder.is_dir():
        raise OutputError(f"{what} {p}: no folder {folder}/ (create it first: "
                          f"mkdir -p {folder})")
    if p.exists() and not os.access(p, os.W_OK):
        raise OutputError(f"{what} {p}: the file exists and is not writable")
    _probe(folder, what, p)
    return p


def picture_file(value: str | os.PathLike, what: str = "--plot") -> Path:
    """:func:`output_file` for a matplotlib picture (PNG unless the name says otherwise)."""
    return output_file(value, what, PICTURE_SUFFIXES, ".png")


def output_folder(value: str | os.PathLike, what: str) -> tuple[Path, bool]:
    """A folder output (``study --out DIR``): created if missing (parents too), checked
    writable. Returns the folder and whether it was created (for the command to say so)."""
    p = Path(value)
    if p.exists() and not p.is_dir():
        raise OutputError(f"{what} {p}: is a file, not a folder")
    created = not p.exists()
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(f"{what} {p}: cannot create the folder: {e.strerror or e}") from None
    _probe(p, what, p)
    return p, created
