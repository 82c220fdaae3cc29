"""Atomic file writes: an existing file is either kept or wholly replaced, never half-written."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

from ..core.errors import show_path  # noqa: F401  (re-exported for io users)


@contextlib.contextmanager
def atomic_write(path: str | Path, mode: str = "w"):
    """Open a temporary file beside ``path`` for writing; when the block ends without an error it
    is made world-readable (mkstemp creates 0600; datasets are shared) and renamed onto ``path``,
    otherwise it is removed."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix="." + path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            yield f
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


# ---------------------------------------------------------------------------- reading inputs

YAML_MAX_BYTES = 256 << 10       # configuration YAML (camchain, rig, target, robot): >100x a real one
YAML_MAX_ALIAS_NODES = 100_000  # nodes that expanding the aliases of a document adds


def save_figure(fig, path: str | Path, close) -> None:
    """Write a matplotlib figure as PNG atomically, then ``close(fig)`` (``plt.close``) also on
    an error."""
    try:
        with atomic_write(path, "wb") as f:
            fig.savefig(f, format="png")
    finally:
        close(fig)


def brief(value, n: int = 60) -> str:
    """repr of a value for an error message, at most ``n`` characters (large nested values are
    never expanded in full)."""
    import reprlib

    r = reprlib.Repr()
    r.maxlist = r.maxdict = r.maxtuple = r.maxset = 8
    r.maxstring = r.maxother = n
    r.maxlevel = 3
    s = r.repr(value)
    return s if len(s) <= n else s[: n - 3] + "..."


def check_regular_file(path, what: str = "file"):
    """InputError unless ``path`` is an existing regular file (after symlinks). Checked with
    stat, before any open: a FIFO, device or socket named like an input would block ``open``
    or read without end."""
    import stat

    from ..core.errors import InputError

    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror}", file=path) from None
    if stat.S_ISDIR(st.st_mode):
        raise InputError(f"cannot read {what}: is a folder", file=path)
    if not stat.S_ISREG(st.st_mode):
        kind = ("a FIFO (named pipe)" if stat.S_ISFIFO(st.st_mode) else
                "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode) else
                "a socket" if stat.S_ISSOCK(st.st_mode) else "not a regular file")
        raise InputError(f"is {kind}, not a regular {what}", file=path)
    return st


def _size(n: int) -> str:
    return f"{n / 1e6:.1f} MB" if n >= 1e6 else f"{n / 1e3:.0f} kB"


def read_text_input(path, what: str = "file", max_bytes: int | None = None, kind: str = "UTF-8") -> str:
    """The text of a regular input file (UTF-8; a byte-order mark is dropped); InputError when
    missing, not a regular file, larger than ``max_bytes`` or not text."""
    from ..core.errors import InputError

    path = Path(path)
    st = check_regular_file(path, what)
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputError(f"{what} is {_size(st.st_size)}, larger than the {_size(max_bytes)} "
                         f"accepted for it (not a {what}?)", file=path)
    try:
        with open(path, "rb") as f:
            data = f.read(max_bytes + 1 if max_bytes is not None else -1)
    except OSError as e:
        raise InputError(f"cannot read {what}: {e.strerror}", file=path) from None
    if max_bytes is not None and len(data) > max_bytes:   # grew since the stat
        raise InputError(f"{what} is larger than the {_size(max_bytes)} accepted for it",
                         file=path)
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise InputError(f"{what} is not a text ({kind}) file", file=path) from None


def _yaml_loader():
    import yaml

    # libyaml's parser and composer (C) when available: ~10x faster than the pure-Python one
    return getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def _alias_growth(root, limit: int) -> int | None:
    """Nodes that expanding the aliases of a composed YAML graph adds (expanded count minus
    distinct nodes), or None when above ``limit`` or recursive. Memoised per node, so a
    "billion laughs" document costs only its own size to check."""
    import yaml

    memo: dict[int, int] = {}
    active: set[int] = set()

    def size(node) -> int | None:
        k = id(node)
        if k in memo:
            return memo[k]
        if k in active:
            return None   # an alias to an enclosing node: infinite expansion
        active.add(k)
        n = 1
        if isinstance(node, yaml.SequenceNode):
            children = node.value
        elif isinstance(node, yaml.MappingNode):
            children = [c for kv in node.value for c in kv]
        else:
            children = ()
        for c in children:
            s = size(c)
            if s is None:
                return None
            n += s
            if n - len(memo) > limit + len(active):
                return None
        active.discard(k)
        memo[k] = n
        return n

    import sys
    old = sys.getrecursionlimit()
    sys.setrecursionlimit(max(old, 10_000))
    try:
        n = size(root)
        return None if n is None or n - len(memo) > limit else n - len(memo)
    except RecursionError:
        return None
    finally:
        sys.setrecursionlimit(old)


def load_yaml(path, what: str = "file", *, max_bytes: int = YAML_MAX_BYTES,
              max_alias_nodes: int = YAML_MAX_ALIAS_NODES):
    """The one safe YAML reader of the project (camchain, rig, target, robot files).

    Safe tags only (``!!python/...`` refused), a size cap, and an alias-expansion limit: a
    document whose aliases expand to more than ``max_alias_nodes`` extra nodes ("billion laughs") or refer
    to themselves is refused before anything is built, so neither memory nor an error message
    ever holds the expanded value. InputError/ConfigError (file, line) in one line.
    """
    import yaml

    from ..core.errors import ConfigError

    path = Path(path)
    text = read_text_input(path, what, max_bytes, kind="YAML")
    loader = _yaml_loader()(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if _alias_growth(node, max_alias_nodes) is None:
            raise ConfigError(f"{what} refused: its aliases (*name) expand to more than {max_alias_nodes} "
                              "values or refer to themselves", file=path,
                              line=node.start_mark.line + 1 if node.start_mark else None)
        return loader.construct_document(node)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        problem = getattr(e, "problem", None) or str(e).splitlines()[0]
        raise ConfigError(f"not valid YAML: {brief(problem, 120)}", file=path,
                          line=None if mark is None else mark.line + 1) from None
    finally:
        loader.dispose()


def check_csv_header(columns, path, line: int = 1) -> list[str]:
    """The stripped header cells of a CSV; InputError when a column name appears twice (one of
    them would be silently ignored)."""
    from ..core.errors import InputError

    cols = [str(c).strip() for c in columns]
    dup = sorted({c for c in cols if cols.count(c) > 1})
    if dup:
        raise InputError(f"column(s) {', '.join(brief(c) for c in dup)} appear more than once in the header",
                         file=path, line=line)
    return cols


def open_text_input(path, what: str = "CSV file"):
    """Open a regular text input for reading (UTF-8, a byte-order mark dropped as spreadsheet
    programs write one; newline='' for the csv module); InputError for FIFOs, devices, ..."""
    check_regular_file(path, what)
    return open(path, newline="", encoding="utf-8-sig")


def pid_alive(pid: int) -> bool:
    """True when a process with this pid exists (signal 0 probes without signalling): the
    owner test of lock files and temporary folders named after their process."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:   # exists, owned by another user
        return True
    except OSError:
        return False
    return True
