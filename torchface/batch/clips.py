"""What a batch tracks: clips from videos, folders, landmark files and manifests, with ids.

Nothing here imports torch: listing and skipping the clips of a re-run takes well under a second.
"""

from __future__ import annotations

import csv
import hashlib
import json
import re
from dataclasses import dataclass, field
from pathlib import Path

__all__ = ["Clip", "clip_id", "collect_clips", "read_manifest", "truthy"]

_LANDMARK_SUFFIXES = (".npz", ".csv")
_SAFE = re.compile(r"[^A-Za-z0-9._-]+")
_ID_OK = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


@dataclass(frozen=True)
class Clip:
    """One clip of a batch.

    Attributes:
        id: the clip's folder name under the batch's output folder (filesystem-safe, unique in
            the batch, the same for the same source on every run).
        source: absolute path of the video, landmark file or folder of images.
        options: per-clip ``torchface track`` options from a manifest, ``{column: text}``
            (columns named like the options, ``focal`` or ``neutral_frame``); empty otherwise.
        origin: where the clip was listed (``"manifest.csv:3"`` or the input path), for
            messages.
    """

    id: str
    source: str
    options: dict = field(default_factory=dict, compare=False)
    origin: str = ""


def clip_id(path) -> str:
    """A stable, filesystem-safe id for a clip: its file stem (unsafe characters replaced, at
    most 60 characters) and 8 hex digits of a hash of its absolute path, so that two
    ``face.mp4`` in different folders get different ids.

    Example:
        >>> clip_id("/data/clips/Anna smiling.mp4")  # doctest: +SKIP
        'Anna_smiling-1c0e5d2a'
    """
    p = Path(path).expanduser().absolute()
    stem = _SAFE.sub("_", p.stem if p.suffix else p.name).strip("._-")[:60] or "clip"
    digest = hashlib.sha1(str(p).encode("utf-8")).hexdigest()[:8]
    return f"{stem}-{digest}"


def _is_manifest(p: Path) -> bool:
    suffix = p.suffix.lower()
    if suffix == ".jsonl":
        return True
    if suffix != ".csv":
        return False
    try:
        with open(p, newline="", encoding="utf-8-sig") as f:
            header = next(csv.reader(f), [])
    except (OSError, UnicodeDecodeError, csv.Error):
        return False
    return "path" in [h.strip().lower() for h in header]


def truthy(text, where: str, column: str) -> bool:
    """A manifest cell as a flag (true/false, yes/no, 1/0, on/off; empty is false).

    Raises:
        ValueError: anything else (named by ``where`` and ``column``).
    """
    t = str(text).strip().lower()
    if t in ("1", "true", "yes", "y", "on"):
        return True
    if t in ("0", "false", "no", "n", "off", ""):
        return False
    raise ValueError(f"{where}: column {column!r} must be true/false or 1/0, got {text!r}")


def read_manifest(path) -> list[Clip]:
    """The clips of a manifest: a CSV with a header, or JSON lines (one object a line).

    A ``path`` column names each clip (relative paths are relative to the manifest's folder);
    an optional ``id`` column names its output folder; every other column is a ``torchface
    track`` option for that clip (``focal``, ``neutral_frame`` or ``neutral-frame``, ``smooth``,
    ``scheme``, ...; a flag such as ``no_preview`` takes true/false). Empty cells keep the
    batch's value.

    Raises:
        ValueError: no ``path`` column, an empty path, a bad id, unreadable JSON (the message
            names the file and line).
    """
    p = Path(path)
    rows: list[tuple[int, dict]] = []
    if p.suffix.lower() == ".jsonl":
        with open(p, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    obj = json.loads(line)
                except json.JSONDecodeError as exc:
                    raise ValueError(f"{p}:{n}: not a JSON object ({exc.msg})") from None
                if not isinstance(obj, dict):
                    raise ValueError(f"{p}:{n}: expected a JSON object with a \"path\", got "
                                     f"{type(obj).__name__}")
                rows.append((n, obj))
    else:
        # utf-8-sig: spreadsheets save CSV with a byte-order mark before "path"
        with open(p, newline="", encoding="utf-8-sig") as f:
            reader = csv.DictReader(f)
            if not reader.fieldnames or "path" not in [h.strip().lower()
                                                      for h in reader.fieldnames]:
                raise ValueError(f"{p}: a manifest needs a 'path' column, got columns "
                                 f"{reader.fieldnames}")
            for n, row in enumerate(reader, 2):
                if None in row:
                    raise ValueError(f"{p}:{n}: more cells than columns")
                rows.append((n, row))
    clips = []
    for n, row in rows:
        where = f"{p}:{n}"
        row = {str(k).strip().lower(): v for k, v in row.items()}
        if "path" not in row:
            raise ValueError(f"{where}: no \"path\"")
        src = "" if row["path"] is None else str(row.pop("path")).strip()
        if not src:
            raise ValueError(f"{where}: empty path")
        source = Path(src).expanduser()
        if not source.is_absolute():
            source = p.parent / source
        source = source.absolute()
        cid = row.pop("id", None)
        cid = None if cid is None or str(cid).strip() == "" else str(cid).strip()
        if cid is not None and not _ID_OK.match(cid):
            raise ValueError(f"{where}: id {cid!r} must be letters, digits, '.', '_' or '-' "
                             "(at most 128, not starting with '.' or '-')")
        options = {}
        for k, v in row.items():
            if v is None or (isinstance(v, str) and v.strip() == ""):
                continue
            if isinstance(v, bool):
                v = "true" if v else "false"
            options[k.replace("-", "_")] = str(v).strip()
        clips.append(Clip(cid or clip_id(source), str(source), options, where))
    return clips


def _folder_clips(folder: Path, exclude: Path | None) -> list[Clip]:
    from torchface.video.landmarks.sources import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS

    found, images = [], False
    for f in sorted(folder.rglob("*")):
        rel = f.relative_to(folder)
        if any(part.startswith(".") for part in rel.parts):
            continue
        if exclude is not None and (f == exclude or exclude in f.parents):
            continue
        if not f.is_file():
            continue
        suffix = f.suffix.lower()
        if suffix in VIDEO_EXTENSIONS or suffix in _LANDMARK_SUFFIXES:
            found.append(Clip(clip_id(f), str(f.absolute()), {}, str(folder)))
        elif suffix in IMAGE_EXTENSIONS and f.parent == folder:
            images = True
    if not found and images:
        # a folder holding only images is one clip, an image sequence (as track reads it)
        return [Clip(clip_id(folder), str(folder.absolute()), {}, str(folder))]
    if not found:
        raise ValueError(f"{folder}: no videos, landmark files (.npz, .csv) or images in it")
    return found


def collect_clips(inputs, *, exclude=None) -> list[Clip]:
    """The clips of a batch's inputs, in order, each once.

    Args:
        inputs: paths of videos, landmark files (``.npz``, OpenFace ``.csv``), folders (every
            video and landmark file under them, hidden ones left out; a folder of images
            only is one image-sequence clip) and manifests (see :func:`read_manifest`).
        exclude: a folder to leave out of folder scans (the batch's output folder, whose
            ``weights.csv`` and ``track_state.npz`` would otherwise look like inputs).

    Returns:
        list of :class:`Clip`. The same source listed twice with the same options is kept once.

    Raises:
        ValueError: a missing input, an empty folder, a bad manifest, or two different clips
            with the same id.
    """
    exclude = None if exclude is None else Path(exclude).absolute()
    clips: list[Clip] = []
    for inp in inputs:
        p = Path(inp).expanduser()
        if not p.exists():
            raise ValueError(f"{p}: no such file or folder")
        if p.is_dir():
            clips += _folder_clips(p.absolute(), exclude)
        elif _is_manifest(p):
            clips += read_manifest(p)
        else:
            clips.append(Clip(clip_id(p), str(p.absolute()), {}, str(inp)))
    unique: dict[str, Clip] = {}
    for c in clips:
        old = unique.get(c.id)
        if old is None:
            unique[c.id] = c
        elif old.source != c.source or old.options != c.options:
            raise ValueError(
                f"clip id {c.id!r} is listed twice ({old.origin} and {c.origin}) with different "
                "sources or options: give the manifest rows their own 'id'")
    return list(unique.values())

