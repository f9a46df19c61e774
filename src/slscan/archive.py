"""Scan archives (format version 1): open safely, list contents, validate.

An archive is a folder, or a .zip / .tar(.gz|.bz2|.xz) of one. Packed archives are
checked entry by entry before anything is extracted: no entry may escape the extraction
folder (``..``, absolute paths), links and device entries are refused, and the declared
size is bounded.
"""

from __future__ import annotations

import re
import shutil
import tarfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

from .errors import SlscanError
from .images import IMAGE_SUFFIXES, read_gray
from .patterns import PatternSet
from .rig import load_rig, pattern_set, rig_problems

PACKED_SUFFIXES = (".zip", ".tar", ".tar.gz", ".tgz", ".tar.bz2", ".tar.xz")
MAX_UNPACKED_BYTES = 64 << 30   # refuse archives that declare more than this in total
MAX_ENTRIES = 200_000
CAMERAS = ("left", "right")


def archive_name(path) -> str:
    """NAME of an archive: its folder name, or the file name without the packing suffix."""
    name = Path(path).name
    for suf in sorted(PACKED_SUFFIXES, key=len, reverse=True):
        if name.lower().endswith(suf):
            return name[: -len(suf)]
    return name


def is_packed(path) -> bool:
    return Path(path).is_file() and Path(path).name.lower().endswith(PACKED_SUFFIXES)


def _natural_key(s: str):
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", s)]


@dataclass
class Archive:
    """An opened scan archive (a folder on disk)."""

    root: Path
    name: str
    rig: dict
    pset: PatternSet
    poses: list
    calib_views: dict = field(default_factory=dict)   # camera -> {view name: path}
    calibration_file: Path | None = None

    def frame_paths(self, pose: str, camera: str) -> list:
        """Frame files of one pose and camera, ordered by frame number."""
        return _frames(self.root / "poses" / pose / camera)


def _entries(folder: Path) -> list:
    """What a folder of an archive holds, hidden entries left out: a copy made on macOS adds
    .DS_Store and AppleDouble ``._000.png`` files that are not the user's data."""
    return [p for p in folder.iterdir() if not p.name.startswith(".")]


def _pose_folders(poses_dir: Path) -> list:
    if not poses_dir.is_dir():
        return []
    return sorted((p for p in _entries(poses_dir) if p.is_dir()), key=lambda p: _natural_key(p.name))


def _frames(folder: Path) -> list:
    if not folder.is_dir():
        return []
    files = [p for p in _entries(folder) if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit()]
    return sorted(files, key=lambda p: int(p.stem))


def _views(folder: Path) -> dict:
    if not folder.is_dir():
        return {}
    files = [p for p in _entries(folder) if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES]
    return {p.stem: p for p in sorted(files, key=lambda p: _natural_key(p.stem))}


def open_archive(path, extract_to=None) -> Archive:
    """Open an archive folder, or safely extract a packed one into ``extract_to``.

    Raises
    ------
    SlscanError
        When rig.yaml is missing or invalid, or a packed archive is unsafe.
    """
    path = Path(path)
    if not path.exists():
        raise SlscanError(f"{path}: no such archive")
    if is_packed(path):
        if extract_to is None:
            raise SlscanError(f"{path}: a packed archive needs a folder to extract into")
        root = safe_extract(path, Path(extract_to))
    elif path.is_dir():
        root = path
    else:
        raise SlscanError(f"{path}: not an archive (expected a folder, .zip or .tar)")
    rig = load_rig(root / "rig.yaml")
    pset = pattern_set(rig)
    poses = [p.name for p in _pose_folders(root / "poses")]
    calib_file = root / "calib" / "calibration.yml"
    return Archive(root=root, name=archive_name(path), rig=rig, pset=pset, poses=poses,
                   calib_views={c: _views(root / "calib" / c) for c in CAMERAS},
                   calibration_file=calib_file if calib_file.is_file() else None)


# -- packed archives ------------------------------------------------------------------

def _check_member_name(archive: Path, name: str) -> PurePosixPath:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        raise SlscanError(f"{archive}: entry {name!r} has an absolute path; refused")
    if ".." in p.parts:
        raise SlscanError(f"{archive}: entry {name!r} escapes the extraction folder; refused")
    return p


def _members(path: Path):
    """Yield (name, size, kind) of every entry, kind in file/dir/link/other, without extracting."""
    if path.name.lower().endswith(".zip"):
        try:
            with zipfile.ZipFile(path) as zf:
                infos = zf.infolist()
        except (zipfile.BadZipFile, OSError, ValueError) as e:
            raise SlscanError(f"{path}: not a readable .zip: {e}") from None
        for info in infos:
            mode = (info.external_attr >> 16) & 0o170000
            kind = "dir" if info.is_dir() else "link" if mode == 0o120000 else "file"
            yield info.filename, info.file_size, kind
        return
    try:
        with tarfile.open(path) as tf:
            # one header at a time: a member declaring an absurd size is refused by the
            # caller before the reader tries to skip its data
            while True:
                m = tf.next()
                if m is None:
                    return
                kind = "file" if m.isfile() else "dir" if m.isdir() else \
                    "link" if (m.issym() or m.islnk()) else "other"
                yield m.name, m.size, kind
    except (tarfile.TarError, OSError, EOFError) as e:
        raise SlscanError(f"{path}: not a readable tar archive: {e}") from None


def check_packed(path) -> list:
    """Entries of a packed archive after the safety checks; raise SlscanError on the first breach."""
    path = Path(path)
    members = []
    total = 0
    for name, size, kind in _members(path):
        members.append((name, size, kind))
        if len(members) > MAX_ENTRIES:
            raise SlscanError(f"{path}: more than {MAX_ENTRIES} entries; refused")
        if kind != "dir" and not [part for part in _check_member_name(path, name).parts if part != "."]:
            raise SlscanError(f"{path}: entry {name!r} names no file; refused")
        if kind == "link":
            raise SlscanError(f"{path}: entry {name!r} is a link; links are refused")
        if kind == "other":
            raise SlscanError(f"{path}: entry {name!r} is not a plain file or folder; refused")
        total += max(int(size), 0)
        if total > MAX_UNPACKED_BYTES:
            raise SlscanError(f"{path}: declares more than {MAX_UNPACKED_BYTES >> 30} GiB unpacked; refused")
    return members


def safe_extract(path, dest) -> Path:
    """Extract a checked .zip/.tar into ``dest`` (atomically) and return the archive's root folder.

    The root is ``dest`` itself, or its single top-level folder when the archive packs one.
    """
    path, dest = Path(path), Path(dest)
    members = check_packed(path)
    tmp = dest.with_name(dest.name + ".tmp-extract")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        if path.name.lower().endswith(".zip"):
            with zipfile.ZipFile(path) as zf:
                for info in zf.infolist():
                    target = tmp / _check_member_name(path, info.filename)
                    if info.is_dir():
                        target.mkdir(parents=True, exist_ok=True)
                        continue
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with zf.open(info) as src, open(target, "wb") as dst:
                        # bounded copy: the declared size is what was checked
                        copied = _bounded_copy(src, dst, info.file_size)
                    if copied != info.file_size:
                        raise SlscanError(f"{path}: entry {info.filename!r} is larger than it declares; refused")
        else:
            with tarfile.open(path) as tf:
                tf.extractall(tmp, filter="data")
    except (OSError, tarfile.TarError, zipfile.BadZipFile) as e:
        # e.g. a file and a folder of one name, or a damaged member
        shutil.rmtree(tmp, ignore_errors=True)
        raise SlscanError(f"{path}: cannot extract: {e}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)
    # a .zip made on macOS adds a __MACOSX folder (resource forks) beside the archive's own
    tops = {PurePosixPath(n).parts[0] for n, _, _ in members if PurePosixPath(n).parts}
    tops = {t for t in tops if t != "__MACOSX" and not t.startswith(".")}
    if not (dest / "rig.yaml").exists() and len(tops) == 1 and (dest / next(iter(tops))).is_dir():
        return dest / next(iter(tops))
    return dest


def _bounded_copy(src, dst, limit: int) -> int:
    n = 0
    while True:
        block = src.read(min(1 << 20, limit - n + 1))
        if not block:
            return n
        n += len(block)
        if n > limit:
            return n
        dst.write(block)


# -- validation -----------------------------------------------------------------------

def archive_problems(path, read_images: bool = True) -> list:
    """Every problem of an archive against the format, one line each (empty = valid).

    Parameters
    ----------
    path : path-like
        Archive folder or packed archive (packed ones are checked for safety and their
        listing validated, then extracted to a temporary folder).
    read_images : bool
        Decode every frame (finds truncated and non-image files, and size mismatches).
    """
    import tempfile

    path = Path(path)
    if is_packed(path):
        with tempfile.TemporaryDirectory(prefix="slscan-validate-") as td:
            try:
                root = safe_extract(path, Path(td) / "a")
            except SlscanError as e:
                return [str(e)]
            return [p.replace(str(root), str(path)) for p in _folder_problems(root, read_images)]
    if not path.is_dir():
        return [f"{path}: not an archive folder, .zip or .tar"]
    return _folder_problems(path, read_images)


def _folder_problems(root: Path, read_images: bool) -> list:
    rig_path = root / "rig.yaml"
    if not rig_path.is_file():
        return [f"{rig_path}: rig.yaml is missing"]
    try:
        import yaml
        rig = yaml.safe_load(rig_path.read_text(encoding="utf-8"))
    except Exception as e:   # any YAML or decoding failure is the user's file, reported as such
        return [f"{rig_path}: not valid YAML: {str(e).splitlines()[0]}"]
    problems = rig_problems(rig, str(rig_path))
    if problems:
        return problems
    pset = pattern_set(rig)
    n_seq = len(pset.sequence)
    problems += _calib_problems(root, rig, read_images)
    poses_dir = root / "poses"
    poses = _pose_folders(poses_dir)
    if not poses:
        problems.append(f"{poses_dir}: no pose folders")
    sizes = {}
    for pose in poses:
        for cam in CAMERAS:
            folder = pose / cam
            if not folder.is_dir():
                problems.append(f"{folder}: camera folder missing (pose {pose.name})")
                continue
            files = _frames(folder)
            stray = [p.name for p in _entries(folder) if p not in files]
            for s in stray:
                problems.append(f"{folder / s}: not a frame (expected NNN.png); pose {pose.name}, {cam} camera")
            numbers = [int(p.stem) for p in files]
            for i in sorted(set(range(n_seq)) - set(numbers)):
                problems.append(f"{folder}: frame {i:03d} missing (pattern {pset.sequence[i]!r}); pose {pose.name}, {cam} camera")
            for p in files:
                if int(p.stem) >= n_seq:
                    problems.append(f"{p}: extra frame: the sequence has only {n_seq} patterns; pose {pose.name}, {cam} camera")
            if len(set(numbers)) != len(numbers):
                problems.append(f"{folder}: two files for one frame number; pose {pose.name}, {cam} camera")
            if read_images:
                for p in files:
                    try:
                        shape = read_gray(p).shape
                    except SlscanError as e:
                        problems.append(f"{e}; pose {pose.name}, {cam} camera")
                        continue
                    first = sizes.setdefault(cam, (shape, p))
                    if shape != first[0]:
                        problems.append(f"{p}: size {shape[1]} x {shape[0]} differs from {first[1].name} of pose "
                                        f"{first[1].parent.parent.name} ({first[0][1]} x {first[0][0]}); "
                                        f"pose {pose.name}, {cam} camera")
    return problems


def _calib_problems(root: Path, rig: dict, read_images: bool) -> list:
    calib = root / "calib"
    if (calib / "calibration.yml").is_file():
        from .calibfile import read_calibration_file
        try:
            read_calibration_file(calib / "calibration.yml")
        except SlscanError as e:
            return [str(e)]
        return []
    views = {c: _views(calib / c) for c in CAMERAS}
    if not views["left"] and not views["right"]:
        return [f"{calib}: neither board views (calib/left, calib/right) nor calib/calibration.yml"]
    out = []
    if "board" not in rig:
        out.append(f"{root / 'rig.yaml'}: board views are present but rig.yaml has no 'board' block")
    if not set(views["left"]) & set(views["right"]):
        out.append(f"{calib}: no view name is present under both left and right (no stereo pair)")
    if read_images:
        for cam, vs in views.items():
            for name, p in vs.items():
                try:
                    read_gray(p)
                except SlscanError as e:
                    out.append(f"{e}; calibration view {name}, {cam} camera")
    return out
