"""3DMatch / 3DLoMatch benchmark files (``gt.log``, ``gt.info``) and Color3DMatch-style scene folders.

Conventions (see ``shared/data/README.md``, section 4, and ``shared/NOTES.md``, benchmark formats):

- ``gt.log``: per pair a header line ``i j n`` (two fragment ids and the number of fragments in the
  scene) followed by 4 lines of a 4x4 matrix. **The matrix of entry** ``(i, j, T)`` **maps fragment**
  ``j`` **into fragment** ``i``'s **frame**: ``x_i = T[:3, :3] @ x_j + T[:3, 3]``. The README checks this
  on the entry ``21 34 60``, which is the ``T_gt`` of ``pairs/nocolor_predator_demo_rk_bin34_to_bin21.npz``
  (source fragment 34, target fragment 21). So, in GeGS' pair convention (``T_gt`` maps src into tgt):
  **src = fragment j, tgt = fragment i, T_gt = T** (no inversion) -- see :func:`log_entry_to_pair_T`.
- ``gt.info``: per pair a header line ``i j n`` followed by 6 lines of a 6x6 information matrix (used by
  the 3DMatch RR test: ``e^T info e / info[0, 0] <= 0.2**2`` with ``e = [t, q.x, q.y, q.z]``).
- Registration recall is evaluated on non-adjacent fragments only (``j - i > 1``): :func:`is_adjacent`.
- Color3DMatch scenes (ColorPCR's release): ``cloud_bin_k.npy``, each an (N, 6) float array of xyz in
  metres then rgb in [0, 1]; read without pickle. The pair list comes from a ``gt.log`` (and ``gt.info``)
  in the folder or given explicitly (ColorPCR's own pickled metadata is not read).

Malformed files raise :class:`~gegs.errors.InputError` naming the file and the 1-based line number.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gegs.errors import InputError, clip_token
from gegs.geometry.se3 import RIGID_EXPECTED, rigid_problem
from gegs.types import Pair, PointCloud

_CLOUD_RE = re.compile(r"^cloud_bin_(\d+)\.npy$")
RIGID_TOL = 1e-3


@dataclass(frozen=True)
class LogEntry:
    """One ``gt.log`` record: fragments ``i`` and ``j`` of a scene with ``n`` fragments, and ``T``
    (4x4 float64) mapping fragment ``j`` into fragment ``i``'s frame."""

    i: int
    j: int
    n: int
    T: np.ndarray

    @property
    def src(self) -> int:
        """The source fragment in GeGS' convention (``j``)."""
        return self.j

    @property
    def tgt(self) -> int:
        """The target fragment in GeGS' convention (``i``)."""
        return self.i


def log_entry_to_pair_T(entry: LogEntry) -> np.ndarray:
    """``T_gt`` of the GeGS pair built from a ``gt.log`` entry: src = fragment ``entry.j``, tgt =
    fragment ``entry.i``, and ``T_gt = entry.T`` unchanged (the log matrix already maps j into i)."""
    return np.array(entry.T, dtype=np.float64)


def is_adjacent(i: int, j: int) -> bool:
    """True for consecutive (or identical) fragments, ``|j - i| <= 1``; 3DMatch RR skips these and
    evaluates only ``j - i > 1``."""
    return abs(int(j) - int(i)) <= 1


# ------------------------------------------------------------------------------------ parsing
def _read_lines(path: Path, what: str) -> list[str]:
    if not path.is_file():
        raise InputError(path, f"{what} not found", expected="an existing text file",
                         got="a directory" if path.is_dir() else "no such file")
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except UnicodeDecodeError as err:
        raise InputError(path, f"{what} is not text", expected="an ASCII/UTF-8 text file",
                         got=f"undecodable byte at offset {err.start}") from None


def read_log_blocks(path: str | Path, rows: int, what: str = "log file") -> list[tuple[tuple[int, int, int], np.ndarray, int]]:
    """Parse the block format shared by ``gt.log``, ``gt.info`` and Redwood/Open3D trajectory ``.log``
    files: a header line of 3 integers, then ``rows`` lines of ``rows`` numbers. Blank lines are skipped.

    Returns:
        A list of ((a, b, c), (rows, rows) float64 matrix, 1-based line number of the header), in
        file order.
    Raises:
        InputError: with the 1-based line number of the first malformed line, or for a truncated block.
    """
    path = Path(path)
    lines = _read_lines(path, what)
    blocks: list[tuple[tuple[int, int, int], np.ndarray, int]] = []
    k = 0
    n_lines = len(lines)

    def next_line() -> tuple[int, list[str]] | None:
        nonlocal k
        while k < n_lines:
            k += 1
            toks = lines[k - 1].split()
            if toks:
                return k, toks
        return None

    while True:
        got = next_line()
        if got is None:
            break
        ln, toks = got
        if len(toks) != 3:
            raise InputError(path, f"line {ln}: bad header", expected="3 integers 'i j n'",
                             got=f"{len(toks)} fields: {clip_token(repr(' '.join(toks)), 80)}")
        try:
            head = (int(toks[0]), int(toks[1]), int(toks[2]))
        except ValueError:
            raise InputError(path, f"line {ln}: bad header", expected="3 integers 'i j n'",
                             got=clip_token(repr(" ".join(toks)), 80)) from None
        M = np.empty((rows, rows), dtype=np.float64)
        for r in range(rows):
            got = next_line()
            if got is None:
                raise InputError(path, f"line {ln}: block '{' '.join(toks)}' is truncated",
                                 expected=f"{rows} matrix lines after the header", got=f"{r} lines before end of file")
            rln, rtoks = got
            if len(rtoks) != rows:
                raise InputError(path, f"line {rln}: bad matrix row", expected=f"{rows} numbers",
                                 got=f"{len(rtoks)} fields: {clip_token(repr(' '.join(rtoks)), 80)}")
            try:
                M[r] = [float(t) for t in rtoks]
            except ValueError:
                raise InputError(path, f"line {rln}: bad matrix row", expected=f"{rows} numbers",
                                 got=clip_token(repr(" ".join(rtoks)), 80)) from None
            if not np.all(np.isfinite(M[r])):
                raise InputError(path, f"line {rln}: non-finite value in matrix row", expected="finite numbers",
                                 got=clip_token(repr(" ".join(rtoks)), 80))
        blocks.append((head, M, ln))
    return blocks


def read_gt_log(path: str | Path, check_rigid: bool = True) -> list[LogEntry]:
    """Read a 3DMatch ``gt.log`` into :class:`LogEntry` records (file order).

    Each entry's ``T`` maps fragment ``j`` into fragment ``i`` (src = j, tgt = i). With ``check_rigid``
    a matrix that is not rigid (tolerance 1e-3) is an error.

    Raises:
        InputError: malformed header or matrix line (with its line number), truncated block, or a
            non-rigid matrix (with its header's line number).
    """
    path = Path(path)
    out = []
    for (i, j, n), T, ln in read_log_blocks(path, 4, "gt.log"):
        problem = rigid_problem(T, RIGID_TOL) if check_rigid else None
        if problem is not None:
            raise InputError(path, f"line {ln}: matrix of entry '{i} {j} {n}' is not rigid",
                             expected=f"{RIGID_EXPECTED} (tol {RIGID_TOL:g})", got=problem)
        out.append(LogEntry(i, j, n, T))
    return out


def read_gt_info(path: str | Path) -> dict[tuple[int, int], np.ndarray]:
    """Read a 3DMatch ``gt.info`` into ``{(i, j): 6x6 float64 information matrix}``.

    Raises:
        InputError: malformed or truncated blocks (with a line number), or the same ``(i, j)`` twice.
    """
    path = Path(path)
    out: dict[tuple[int, int], np.ndarray] = {}
    for (i, j, _n), M, ln in read_log_blocks(path, 6, "gt.info"):
        if (i, j) in out:
            raise InputError(path, f"line {ln}: duplicate entry '{i} {j}'",
                             expected="each (i, j) once", got="a second block")
        out[(i, j)] = M
    return out


def _fmt_row(row: Iterable[float]) -> str:
    return "\t".join(repr(float(v)) for v in row)


def write_gt_log(path: str | Path, entries: Iterable[LogEntry]) -> Path:
    """Write entries as a ``gt.log`` (tab-separated; values in shortest round-trip form, so reading the
    file back gives bit-identical matrices). Returns the path."""
    path = Path(path)
    parts = []
    for e in entries:
        T = np.asarray(e.T, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(path, f"entry '{e.i} {e.j}' has a matrix of the wrong shape",
                             expected="(4, 4)", got=str(T.shape))
        parts.append(f"{int(e.i)}\t{int(e.j)}\t{int(e.n)}\n" + "".join(_fmt_row(r) + "\n" for r in T))
    path.write_text("".join(parts), encoding="utf-8")
    return path


def write_gt_info(path: str | Path, info: dict[tuple[int, int], np.ndarray], n: int | dict[tuple[int, int], int]) -> Path:
    """Write ``{(i, j): 6x6}`` as a ``gt.info``. ``n`` is the scene's fragment count (the header's
    third field), or a per-pair dict of it. Returns the path."""
    path = Path(path)
    parts = []
    for (i, j), M in info.items():
        M = np.asarray(M, dtype=np.float64)
        if M.shape != (6, 6):
            raise InputError(path, f"entry '{i} {j}' has a matrix of the wrong shape",
                             expected="(6, 6)", got=str(M.shape))
        nn = n[(i, j)] if isinstance(n, dict) else n
        parts.append(f"{int(i)}\t{int(j)}\t{int(nn)}\n" + "".join(_fmt_row(r) + "\n" for r in M))
    path.write_text("".join(parts), encoding="utf-8")
    return path


# ----------------------------------------------------------------------------- Color3DMatch
def load_color3dmatch_cloud(path: str | Path, name: str = "") -> PointCloud:
    """Read one Color3DMatch ``cloud_bin_k.npy``: an (N, 6) float array, xyz (metres) then rgb in [0, 1].

    Non-finite rows are dropped with a counted warning. Raises :class:`InputError` for a file that is
    not a plain ``.npy`` (pickles are refused), the wrong shape or dtype, or colors outside [0, 1].
    """
    from gegs.data.pairs import validate_cloud_arrays

    path = Path(path)
    if not path.is_file():
        raise InputError(path, "cloud file not found", expected="an existing cloud_bin_k.npy", got="no such file")
    try:
        a = np.load(path, allow_pickle=False)
    except (ValueError, OSError, EOFError) as err:
        raise InputError(path, "not a readable .npy array", expected="an (N, 6) float .npy (no pickle)",
                         got=f"{type(err).__name__}: {err}") from None
    if not isinstance(a, np.ndarray):
        a.close()
        raise InputError(path, "not a single .npy array", expected="an (N, 6) float .npy", got="an .npz archive")
    if a.ndim != 2 or a.shape[1] != 6:
        raise InputError(path, "cloud array has the wrong shape", expected="(N, 6): x y z r g b",
                         got=str(tuple(a.shape)))
    if a.dtype.kind != "f":
        raise InputError(path, "cloud array must be floating point", expected="float32/float64 (N, 6)",
                         got=f"dtype {a.dtype}")
    return validate_cloud_arrays(a[:, :3], a[:, 3:], path, xyz_field="xyz (cols 0-2)",
                                 rgb_field="rgb (cols 3-5)", name=name or path.stem)


class Color3DMatchScene:
    """A Color3DMatch-style scene folder: ``cloud_bin_k.npy`` fragments plus a ``gt.log`` (and optional
    ``gt.info``).

    Args:
        folder: the scene folder (its name is the scene name).
        gt_log: the pair list; default ``folder/gt.log`` when it exists.
        gt_info: information matrices; default ``folder/gt.info`` when it exists.

    Attributes:
        fragments: sorted fragment ids ``k`` found as ``cloud_bin_k.npy``.
    """

    def __init__(self, folder: str | Path, gt_log: str | Path | None = None, gt_info: str | Path | None = None):
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise InputError(self.folder, "scene folder not found", expected="a folder of cloud_bin_k.npy",
                             got="no such folder" if not self.folder.exists() else "a file")
        self.name = self.folder.name
        self.fragments: list[int] = sorted(
            int(m.group(1)) for p in self.folder.iterdir() if (m := _CLOUD_RE.match(p.name))
        )
        if not self.fragments:
            found = sorted(p.name for p in self.folder.iterdir())[:8]
            raise InputError(self.folder, "no fragments in scene folder", expected="cloud_bin_k.npy files",
                             got=f"{found}" if found else "an empty folder")
        default_log, default_info = self.folder / "gt.log", self.folder / "gt.info"
        self.gt_log = Path(gt_log) if gt_log is not None else (default_log if default_log.is_file() else None)
        self.gt_info = Path(gt_info) if gt_info is not None else (default_info if default_info.is_file() else None)
        self._entries: list[LogEntry] | None = None
        self._info: dict[tuple[int, int], np.ndarray] | None = None

    def __repr__(self) -> str:
        return f"Color3DMatchScene({str(self.folder)!r}, {len(self.fragments)} fragments)"

    def cloud_path(self, k: int) -> Path:
        return self.folder / f"cloud_bin_{int(k)}.npy"

    def load_cloud(self, k: int) -> PointCloud:
        """Fragment ``k`` as a colored :class:`PointCloud` (named ``<scene>/cloud_bin_k``)."""
        if int(k) not in self.fragments:
            raise InputError(self.cloud_path(k), f"fragment {k} is not in scene '{self.name}'",
                             expected=f"one of {self.fragments[:10]}{' ...' if len(self.fragments) > 10 else ''}",
                             got=int(k))
        return load_color3dmatch_cloud(self.cloud_path(k), name=f"{self.name}/cloud_bin_{int(k)}")

    @property
    def entries(self) -> list[LogEntry]:
        """The ``gt.log`` entries (read on first use)."""
        if self._entries is None:
            if self.gt_log is None:
                raise InputError(self.folder, "no pair list for this scene", expected="gt.log in the folder "
                                 "or given as gt_log=", got="no gt.log")
            self._entries = read_gt_log(self.gt_log)
        return self._entries

    @property
    def info(self) -> dict[tuple[int, int], np.ndarray] | None:
        """The ``gt.info`` matrices, or None when there is no ``gt.info``."""
        if self._info is None and self.gt_info is not None:
            self._info = read_gt_info(self.gt_info)
        return self._info

    @staticmethod
    def is_adjacent(i: int, j: int) -> bool:
        """Consecutive fragments (``|j - i| <= 1``), which 3DMatch registration recall does not evaluate."""
        return is_adjacent(i, j)

    def pairs(self, skip_adjacent: bool = False) -> Iterator[Pair]:
        """Yield one :class:`Pair` per ``gt.log`` entry ``i j n``: src = ``cloud_bin_j``, tgt =
        ``cloud_bin_i``, ``T_gt`` = the log matrix (maps j into i). ``meta`` holds the scene, the
        fragment ids, ``n_fragments``, ``adjacent``, ``gt_kind`` and, with a ``gt.info``, ``info``
        (6x6 as nested lists). Clouds are loaded as each pair is yielded.

        Args:
            skip_adjacent: leave out pairs with ``|j - i| <= 1`` (the 3DMatch RR protocol).
        """
        for e in self.entries:
            if skip_adjacent and is_adjacent(e.i, e.j):
                continue
            yield self.pair(e)

    def pair(self, e: LogEntry) -> Pair:
        """The :class:`Pair` of one ``gt.log`` entry (see :meth:`pairs`); loads its two clouds."""
        info = self.info
        adjacent = is_adjacent(e.i, e.j)
        meta = {
            "dataset": "Color3DMatch-style scene",
            "scene": self.name,
            "src_fragment": e.j,
            "tgt_fragment": e.i,
            "n_fragments": e.n,
            "adjacent": adjacent,
            "gt_kind": f'dataset_gt (gt.log entry "{e.i} {e.j} {e.n}")',
            "frame": "fragment frames",
            "has_rgb": True,
        }
        if info is not None and (e.i, e.j) in info:
            meta["info"] = info[(e.i, e.j)].tolist()
        return Pair(self.load_cloud(e.j), self.load_cloud(e.i), log_entry_to_pair_T(e), meta,
                    name=f"{self.name}_bin{e.j}_to_bin{e.i}")
