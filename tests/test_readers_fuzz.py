"""Seeded fuzzing of the readers: a damaged file is read exactly or refused, never garbage.

Each format gets ``N_MUTATIONS`` mutations of small valid files (byte flips, truncations,
appended / inserted / deleted bytes and edits of the header fields). For every mutated file the
reader must either raise :class:`StereoFileError` whose message holds the file's path, or
return one of the arrays the test allows for that mutation:

* the original, whenever the mutation cannot change what the file says (or a header field
  whose value does not matter, like the PFM scale's magnitude);
* what the mutated bytes still legitimately encode where no reader can tell a change from the
  original: a PFM value changed to another plausible disparity, a PFM header whose width and
  height keep the pixel count, a calib.txt value changed to another valid value. Those results
  must still pass the format's rules (plausible disparities, a well-formed calib).

Any other result, and any other exception, fails the test. The counts per outcome are printed
(``pytest -s``).
"""

from __future__ import annotations

import struct
import zlib
from collections import Counter

import cv2
import numpy as np
import pytest

from icg_lightning.data.io import StereoFileError, read_kitti_disparity, read_pfm
from icg_lightning.data.middlebury import CALIB_REQUIRED, read_middlebury_calib

N_MUTATIONS = 600
H, W = 6, 12  # 24-byte rows of 16-bit gray, so the PNG can be reinterpreted (see _png_recode)


def _outcome(read, path, accept) -> str:
    """Read ``path``: ``"raised"`` (naming it), or what ``accept`` calls the result, else fail.

    ``accept(result)`` says ``"original"``, ``"other"`` (allowed but not the original) or None.
    """
    try:
        out = read(path)
    except StereoFileError as err:
        assert str(path) in str(err), f"error does not name the file: {err}"
        return "raised"
    verdict = accept(out)
    assert verdict is not None, f"{path.name}: reader returned what it must not: {out!r}"
    return verdict


def _one_of(allowed: list, same):
    """``accept`` for a list of allowed results: the first is the original."""

    def accept(out):
        for i, candidate in enumerate(allowed):
            if candidate is not None and same(out, candidate):
                return "original" if i == 0 else "other"
        return None

    return accept


def _report(name: str, outcomes: Counter) -> Counter:
    """Print the outcomes per mutation kind; return the totals per outcome."""
    totals = Counter()
    for (_, outcome), n in outcomes.items():
        totals[outcome] += n
    rows = sorted(outcomes.items())
    print(f"\n{name}: {sum(totals.values())} mutations, {dict(totals)}; per kind: {dict(rows)}")  # noqa: T201 - the fuzz report (pytest -s)
    assert sum(totals.values()) == N_MUTATIONS >= 500
    assert totals["raised"] > 0 and totals["original"] > 0
    return totals


# --- PFM ---------------------------------------------------------------------------------


def _plausible(arr: np.ndarray) -> bool:
    """What read_pfm(max_disparity="width") promises: finite values in [-1, W + 1], not tiny."""
    finite = arr[np.isfinite(arr)]
    tiny = (finite != 0) & (np.abs(finite) < 1e-10)
    return bool(np.all((finite >= -1) & (finite <= arr.shape[1] + 1)) and not tiny.any())


def _same_array(out, expected) -> bool:
    return (
        out.dtype == np.float32
        and out.shape == expected.shape
        and np.array_equal(out, expected, equal_nan=True)
        and _plausible(out)
    )


def _pfm_base(rng, magic: bytes, little_endian: bool):
    shape = (H, W) if magic == b"Pf" else (H, W, 3)
    arr = rng.uniform(0.5, W - 0.5, size=shape).astype(np.float32)
    flat = arr.reshape(-1)
    flat[[3, 10, 17]] = (np.inf, np.nan, 0.0)  # "unknown" values and a zero must survive
    endian = "<" if little_endian else ">"
    scale = b"-1.0" if little_endian else b"1.0"
    header = magic + b"\n" + f"{W} {H}\n".encode() + scale + b"\n"
    return header, np.flipud(arr).astype(endian + "f4").tobytes(), arr, endian


def _decode(payload: bytes, endian: str, shape) -> np.ndarray | None:
    """What a payload legitimately says under an intact header (None: wrong size)."""
    if len(payload) != 4 * int(np.prod(shape)):
        return None
    return np.flipud(np.frombuffer(payload, endian + "f4").reshape(shape)).astype(np.float32)


def _pfm_mutation(rng, header: bytes, payload: bytes, arr: np.ndarray, endian: str):
    """One mutated file and the arrays a correct reader may return for it (original first)."""
    data = header + payload
    kind = str(
        rng.choice(
            ["flip", "header_flip", "truncate", "append", "insert", "delete", "scale", "size"]
            + ["magic", "byteswap", "comment"]
        )
    )
    allowed = [arr]
    if kind == "flip":  # anywhere: almost always the payload
        pos = int(rng.integers(len(data)))
        mutated = bytearray(data)
        mutated[pos] = (mutated[pos] + int(rng.integers(1, 256))) % 256
        if pos >= len(header):
            other = _decode(bytes(mutated[len(header) :]), endian, arr.shape)
            allowed.append(other)
        return kind, bytes(mutated), allowed
    if kind == "header_flip":
        pos = int(rng.integers(len(header)))
        mutated = bytearray(data)
        mutated[pos] = (mutated[pos] + int(rng.integers(1, 256))) % 256
        return kind, bytes(mutated), allowed
    if kind == "truncate":
        return kind, data[: int(rng.integers(len(data)))], []
    if kind == "append":
        return kind, data + rng.bytes(int(rng.integers(1, 17))), []
    if kind == "insert":
        pos = int(rng.integers(len(data) + 1))
        return kind, data[:pos] + rng.bytes(1) + data[pos:], allowed
    if kind == "delete":
        pos = int(rng.integers(len(data)))
        return kind, data[:pos] + data[pos + 1 :], allowed
    lines = header.split(b"\n")  # magic, size, scale, b""
    if kind == "scale":
        sign_flipped = b"1.0" if lines[2].startswith(b"-") else b"-1.0"
        choices = [b"0", b"-0", b"0.0", b"nan", b"-nan", b"inf", b"-inf", b"abc", b"", b"1e-50"]
        benign = [lines[2].replace(b"1.0", b"2.5"), lines[2].replace(b"1.0", b"1")]
        lines[2] = [*choices, sign_flipped, *benign][int(rng.integers(len(choices) + 3))]
    elif kind == "size":
        sizes = [(W + 1, H), (W - 1, H), (W, H + 1), (W, H - 1), (0, H), (W, 0), (W, H * 3)]
        same_count = [(H, W), (2 * W, H // 2), (8, 9), (W * H, 1), (4, 18)]
        width, height = [*sizes, *same_count][int(rng.integers(len(sizes) + len(same_count)))]
        lines[1] = f"{width} {height}".encode()
        if width * height == W * H:
            shape = (height, width) + arr.shape[2:]
            allowed.append(_decode(payload, endian, shape))
    elif kind == "magic":
        lines[0] = [b"PF", b"Pf", b"pf", b"P6", b"PG", b"", b"Pf "][int(rng.integers(7))]
    elif kind == "byteswap":  # the data of the other byte order under this header
        other = ">" if endian == "<" else "<"
        payload = np.frombuffer(payload, endian + "f4").astype(other + "f4").tobytes()
        allowed = []
    elif kind == "comment":
        lines.insert(1, b"# written by a tool that comments")
    return kind, b"\n".join(lines) + payload, allowed


def test_pfm_mutations_are_read_exactly_or_refused(tmp_path):
    rng = np.random.default_rng(20240611)
    bases = [_pfm_base(rng, b"Pf", True), _pfm_base(rng, b"Pf", False)]
    bases.append(_pfm_base(rng, b"PF", True))
    outcomes = Counter()
    read = lambda p: read_pfm(p, max_disparity="width")  # noqa: E731 - the strict check
    for i in range(N_MUTATIONS):
        header, payload, arr, endian = bases[i % len(bases)]
        kind, data, allowed = _pfm_mutation(rng, header, payload, arr, endian)
        path = tmp_path / f"m{i:04d}.pfm"
        path.write_bytes(data)
        outcomes[kind, _outcome(read, path, _one_of(allowed, _same_array))] += 1
    _report("PFM", outcomes)
    assert len({kind for kind, _ in outcomes}) == 11


# --- KITTI 16-bit PNG --------------------------------------------------------------------


def _png_recode(data: bytes, bit_depth: int, colour: int, width: int) -> bytes:
    """The same IDAT under an IHDR of another pixel format, with a correct CRC: a valid PNG."""
    ihdr = bytearray(data[8 : 8 + 25])  # length, type, 13 data bytes, CRC
    ihdr[8:12] = struct.pack(">I", width)
    ihdr[16], ihdr[17] = bit_depth, colour
    ihdr[21:25] = struct.pack(">I", zlib.crc32(bytes(ihdr[4:21])))
    return data[:8] + bytes(ihdr) + data[33:]


def _same_png(out, expected) -> bool:
    disp, valid = out
    return (
        disp.dtype == np.float32
        and np.array_equal(disp, expected.astype(np.float32) / 256)
        and np.array_equal(valid, expected > 0)
    )


def _png_mutation(rng, data: bytes):
    kind = str(rng.choice(["flip", "truncate", "append", "insert", "delete", "recode"]))
    pos = int(rng.integers(len(data)))
    if kind == "flip":
        mutated = bytearray(data)
        mutated[pos] = (mutated[pos] + int(rng.integers(1, 256))) % 256
        return kind, bytes(mutated)
    if kind == "truncate":
        return kind, data[:pos]
    if kind == "append":  # after IEND: ignored by PNG decoders, the image is intact
        return kind, data + rng.bytes(int(rng.integers(1, 17)))
    if kind == "insert":
        return kind, data[:pos] + rng.bytes(1) + data[pos:]
    if kind == "delete":
        return kind, data[:pos] + data[pos + 1 :]
    # Same 24-byte rows read as 8-bit gray, RGB or RGBA, or 16-bit RGB / gray+alpha / RGBA.
    formats = [(8, 0, 24), (8, 2, 8), (8, 6, 6), (8, 4, 12), (16, 2, 4), (16, 4, 6), (16, 6, 3)]
    return kind, _png_recode(data, *formats[int(rng.integers(len(formats)))])


def test_kitti_png_mutations_are_read_exactly_or_refused(tmp_path):
    rng = np.random.default_rng(20240612)
    raw = rng.integers(1, 65536, size=(H, W)).astype(np.uint16)
    raw[rng.random((H, W)) < 0.3] = 0  # sparse ground truth
    ok, encoded = cv2.imencode(".png", raw)
    assert ok
    data = encoded.tobytes()
    assert data[12:16] == b"IHDR" and data[24:26] == bytes([16, 0])  # 16-bit gray
    outcomes = Counter()
    for i in range(N_MUTATIONS):
        kind, mutated = _png_mutation(rng, data)
        allowed = [] if kind == "recode" else [raw]
        path = tmp_path / f"m{i:04d}.png"
        path.write_bytes(mutated)
        outcomes[kind, _outcome(read_kitti_disparity, path, _one_of(allowed, _same_png))] += 1
    assert _report("KITTI PNG", outcomes)["other"] == 0


# --- Middlebury calib.txt ----------------------------------------------------------------

CALIB = (
    "cam0=[1038.018 0 322.037; 0 1038.018 243.393; 0 0 1]\n"
    "cam1=[1038.018 0 375.308; 0 1038.018 243.393; 0 0 1]\n"
    "doffs=53.271\nbaseline=176.252\nwidth=718\nheight=496\nndisp=73\nisint=0\n"
    "vmin=8\nvmax=65\ndyavg=0\ndymax=0\n"
)
BAD_VALUES = ["abc", "0", "-1", "nan", "inf", "", "1e999", "7.5", "[1 2 3]", "1_0", "0x10"]


def _well_formed(calib: dict) -> bool:
    """The calib rules, written out independently of the reader."""
    if not set(CALIB_REQUIRED) <= set(calib) <= set(CALIB_REQUIRED) | {"dyavg", "dymax"}:
        return False
    ints = {k: calib[k] for k in ("width", "height", "ndisp", "isint")}
    reals = [calib[k] for k in ("doffs", "baseline", "vmin", "vmax")]
    return (
        all(isinstance(v, int) for v in ints.values())
        and min(ints["width"], ints["height"], ints["ndisp"]) >= 1
        and ints["isint"] in (0, 1)
        and all(isinstance(v, int | float) and np.isfinite(v) for v in reals)
        and calib["baseline"] > 0
        and 0 <= calib["vmin"] <= calib["vmax"] <= calib["ndisp"]
        and all(str(calib[k]).startswith("[") for k in ("cam0", "cam1"))
    )


def _accept_calib(original: dict):
    def accept(out: dict):
        if out == original:
            return "original"
        changed = {k for k in set(out) | set(original) if out.get(k) != original.get(k)}
        # a single line that still says something valid: a value, or an optional line dropped
        return "other" if len(changed) == 1 and _well_formed(out) else None

    return accept


def _calib_mutation(rng, text: str):
    data = text.encode()
    kind = str(
        rng.choice(["flip", "truncate", "append", "insert", "delete", "value", "line", "key"])
    )
    pos = int(rng.integers(len(data)))
    # Mostly printable ASCII, which is what survives as text; sometimes any byte.
    char = bytes([int(rng.integers(32, 127))]) if rng.random() < 0.8 else rng.bytes(1)
    if kind == "flip":
        return kind, data[:pos] + char + data[pos + 1 :]
    if kind == "truncate":
        return kind, data[:pos]
    if kind == "append":
        return kind, data + bytes(rng.integers(32, 127, size=int(rng.integers(1, 17))).tolist())
    if kind == "insert":
        return kind, data[:pos] + char + data[pos:]
    if kind == "delete":
        return kind, data[:pos] + data[pos + 1 :]
    lines = text.splitlines()
    n = int(rng.integers(len(lines)))
    key = lines[n].split("=")[0]
    if kind == "value":
        lines[n] = f"{key}={BAD_VALUES[int(rng.integers(len(BAD_VALUES)))]}"
    elif kind == "line":  # drop it, repeat it, or lose its '='
        edit = int(rng.integers(3))
        lines[n : n + 1] = [[], [lines[n], lines[n]], [lines[n].replace("=", " ")]][edit]
    else:  # rename the key: an unknown key and a missing one
        lines[n] = lines[n].replace(key, key[::-1] + "x", 1)
    return kind, ("\n".join(lines) + "\n").encode()


def test_calib_mutations_are_read_exactly_or_refused(tmp_path):
    rng = np.random.default_rng(20240613)
    (tmp_path / "calib.txt").write_text(CALIB)
    original = read_middlebury_calib(tmp_path / "calib.txt")
    assert _well_formed(original) and original["ndisp"] == 73
    outcomes = Counter()
    for i in range(N_MUTATIONS):
        kind, mutated = _calib_mutation(rng, CALIB)
        path = tmp_path / f"c{i:04d}" / "calib.txt"
        path.parent.mkdir()
        path.write_bytes(mutated)
        outcomes[kind, _outcome(read_middlebury_calib, path, _accept_calib(original))] += 1
    _report("calib.txt", outcomes)


@pytest.mark.parametrize("reader", [read_pfm, read_kitti_disparity, read_middlebury_calib])
def test_empty_and_random_files_are_refused(tmp_path, reader):
    rng = np.random.default_rng(7)
    for i, data in enumerate([b"", b"\n", rng.bytes(64), rng.bytes(4096)]):
        path = tmp_path / f"r{i}"
        path.write_bytes(data)
        with pytest.raises(StereoFileError, match=str(path)):
            reader(path)
