"""Pose estimates in the BOP results format (``scene_id,im_id,obj_id,score,R,t,time``; R
row-major, t in millimetres), as the BOP toolkit reads and writes them."""

import csv
from pathlib import Path

import numpy as np

BOP_HEADER = ("scene_id", "im_id", "obj_id", "score", "R", "t", "time")


def write_bop_csv(path, rows) -> Path:
    """Write pose estimates in the BOP results format.

    rows: dicts with scene_id, im_id, obj_id (ints), score (float), R (3,3), t (3,) in METRES
    (written as millimetres), time (seconds per image, -1 if unknown; default -1). The file
    has the header ``scene_id,im_id,obj_id,score,R,t,time``; R is 9 numbers row-major and t 3
    numbers in mm, space-separated.
    """
    path = Path(path)
    lines = [",".join(BOP_HEADER)]
    for i, row in enumerate(rows):
        try:
            R = np.asarray(row["R"], dtype=np.float64).reshape(9)
            t = np.asarray(row["t"], dtype=np.float64).reshape(3) * 1000.0
            fields = [str(int(row["scene_id"])), str(int(row["im_id"])), str(int(row["obj_id"])),
                      repr(float(row["score"])), " ".join(repr(float(x)) for x in R),
                      " ".join(repr(float(x)) for x in t), repr(float(row.get("time", -1.0)))]
        except (KeyError, ValueError, TypeError) as exc:
            raise ValueError(f"row {i}: {exc!r}") from exc
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n")
    return path


def _numbers(text: str, count: int, what: str, where: str) -> np.ndarray:
    """``count`` space-separated finite numbers of a CSV field."""
    parts = text.split()
    if len(parts) != count:
        raise ValueError(f"{where}: {what} needs {count} space-separated numbers, got {len(parts)}")
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise ValueError(f"{where}: {what} is not numeric: {text!r}") from None
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{where}: {what} is not finite: {text!r}")
    return values


def read_bop_csv(path) -> list[dict]:
    """Read a BOP results CSV (see `write_bop_csv`) into rows with R (3,3) and t (3,) in
    METRES. Blank lines are skipped. Raises ValueError naming the file and line number on a
    wrong header, a wrong field count, or a field that does not parse."""
    path = Path(path)
    rows = []
    with path.open(newline="") as fh:
        for lineno, fields in enumerate(csv.reader(fh), start=1):
            where = f"{path}:{lineno}"
            if lineno == 1:
                if tuple(f.strip() for f in fields) != BOP_HEADER:
                    raise ValueError(f"{where}: header must be {','.join(BOP_HEADER)}, got {','.join(fields)!r}")
                continue
            if not fields or all(not f.strip() for f in fields):
                continue
            if len(fields) != len(BOP_HEADER):
                raise ValueError(f"{where}: expected {len(BOP_HEADER)} fields, got {len(fields)}")
            try:
                ids = [int(fields[i]) for i in range(3)]
            except ValueError:
                raise ValueError(f"{where}: scene_id, im_id and obj_id must be integers") from None
            score = _numbers(fields[3], 1, "score", where)[0]
            R = _numbers(fields[4], 9, "R", where).reshape(3, 3)
            t = _numbers(fields[5], 3, "t", where) / 1000.0
            time_s = _numbers(fields[6], 1, "time", where)[0]
            rows.append(dict(scene_id=ids[0], im_id=ids[1], obj_id=ids[2], score=float(score), R=R, t=t,
                             time=float(time_s)))
    if not rows and not path.read_text().strip():
        raise ValueError(f"{path}:1: empty file, no header")
    return rows
