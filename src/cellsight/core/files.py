"""Reading the small JSON files users hand us (T.json, state.json), with one-line errors; writing outputs atomically
(a temp file beside the target, renamed over it: a reader never sees half a file, an error leaves none behind)."""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from cellsight.core.errors import ConfigError, InputError


def read_json(path: str | os.PathLike[str], missing: str) -> Any:
    """Parsed JSON of ``path`` (a UTF-8 BOM is allowed); InputError "<path>: <missing>" when absent, ConfigError when
    not JSON (nesting too deep for the parser included)."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: {missing}")
    try:
        return json.loads(p.read_text(encoding="utf-8-sig"))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise ConfigError(f"{p}: not valid JSON ({e.__class__.__name__})") from None
    except OSError as e:
        raise InputError(f"{p}: cannot read ({e.strerror})") from None


#: Flow collections ([...], {...}) nested deeper than this are not configuration: PyYAML's scanner takes time
#: quadratic in the nesting (a 3000-deep "[[[..." of 3 kB takes ~0.5 s, 1 MiB of it hours), so refuse before parsing.
MAX_YAML_FLOW_DEPTH = 64
_FLOW_BRACKETS = re.compile(r"[\[\]{}]")


def check_yaml_nesting(text: str, source: str) -> None:
    """ConfigError "<source>: ..." when ``text`` nests [ / { more than MAX_YAML_FLOW_DEPTH deep (brackets inside
    quoted strings count too: no real config comes near the limit)."""
    depth = 0
    for b in _FLOW_BRACKETS.findall(text):
        depth = depth + 1 if b in "[{" else max(depth - 1, 0)
        if depth > MAX_YAML_FLOW_DEPTH:
            raise ConfigError(f"{source}: YAML nested more than {MAX_YAML_FLOW_DEPTH} levels deep; not a "
                              "configuration file")


@functools.cache
def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _file_mode(base: int = 0o666) -> int:
    """What ``open(path, "w")`` (``mkdir`` with base 0o777) would give: ``base`` less the umask (mkstemp and mkdtemp
    make 0o600 / 0o700)."""
    return base & ~_umask()


def write_atomic(path: str | os.PathLike[str], data: bytes | str) -> Path:
    """Write ``data`` (str as UTF-8) to a temp file in ``path``'s folder and rename it over ``path``; the temp file
    is removed on any error. OSError (read-only folder, a file where a folder should be) propagates."""
    p = Path(path)
    raw = data.encode("utf-8") if isinstance(data, str) else data
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(raw)
        os.chmod(tmp, _file_mode())
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return p


def write_image(path: str | os.PathLike[str], img: Any, params: Sequence[int] = ()) -> Path:
    """Write an image (BGR, as OpenCV draws it) with the codec of ``path``'s suffix, as ``cv2.imwrite`` would (same
    bytes), atomically; InputError when it cannot be encoded."""
    import cv2

    p = Path(path)
    try:
        ok, buf = cv2.imencode(p.suffix or ".png", img, list(params))
    except cv2.error:
        ok = False
    if not ok:
        raise InputError(f"{p}: could not encode the image")
    return write_atomic(p, buf.tobytes())


def copy_atomic(src: str | os.PathLike[str], dst: str | os.PathLike[str]) -> Path:
    """``shutil.copyfile(src, dst)`` through a temp file beside ``dst``."""
    d = Path(dst)
    fd, name = tempfile.mkstemp(prefix=f".{d.name}.", suffix=".tmp", dir=d.parent)
    os.close(fd)
    tmp = Path(name)
    try:
        shutil.copyfile(src, tmp)
        os.chmod(tmp, _file_mode())
        os.replace(tmp, d)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return d


def write_folder_atomic(path: str | os.PathLike[str], write: Callable[[Path], Any]) -> Path:
    """Let ``write(tmp)`` fill a temp folder beside ``path``, then move its files into ``path`` (created when
    missing; other files there are kept), each by a rename: every file appears whole. The temp folder is removed
    on any error."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent))
    try:
        write(tmp)
        if not p.exists():
            os.chmod(tmp, _file_mode(0o777))
            os.replace(tmp, p)  # the whole folder at once
            return p
        for f in sorted(tmp.iterdir()):
            os.replace(f, p / f.name)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return p
