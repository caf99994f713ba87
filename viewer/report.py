"""HTML reports: images, metrics tables, plots and text in one self-contained folder.

A :class:`Report` collects items in order and :meth:`Report.write` puts ``report.html`` and its PNGs
into a folder, every file written to a temporary name and renamed, the HTML last, so a reader never
sees a half-written report. :func:`build_report` makes one from the ``*.png``, ``*.json`` and
``*.csv`` files an experiment left in its results folder.
"""
from __future__ import annotations

import csv
import html
import io
import json
import logging
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

__all__ = ["Report", "build_report"]

logger = logging.getLogger(__name__)

_CSS = """body{font-family:system-ui,sans-serif;max-width:1200px;margin:2em auto;color:#222}
h1{font-size:1.6em}h2{font-size:1.25em;margin-top:1.6em;border-bottom:1px solid #ddd}
figure{margin:1em 0}img{max-width:100%;border:1px solid #eee}figcaption{color:#555;font-size:.9em}
table{border-collapse:collapse;margin:.6em 0;font-size:.9em}td,th{border:1px solid #ccc;padding:3px 8px}
th{background:#f4f4f4}td.num{text-align:right;font-family:monospace}pre{background:#f7f7f7;padding:.6em}"""


def _atomic_write_bytes(path: Path, data: bytes) -> None:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _png_bytes(img: np.ndarray) -> bytes:
    from PIL import Image
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG", optimize=True)
    return buf.getvalue()


def _cell(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return f"<td>{v}</td>"
    if isinstance(v, (int, np.integer)):
        return f'<td class="num">{int(v)}</td>'
    if isinstance(v, (float, np.floating)):
        return f'<td class="num">{float(v):.6g}</td>'
    return f"<td>{html.escape(str(v))}</td>"


def _normalise_table(rows, columns=None) -> tuple[list[str], list[list]]:
    """rows: list of dicts, dict of scalars (key/value), dict of equal-length lists, or 2-D list."""
    if isinstance(rows, dict):
        vals = list(rows.values())
        if vals and all(isinstance(v, (list, tuple, np.ndarray)) for v in vals) and \
                len({len(v) for v in vals}) == 1:
            cols = [str(k) for k in rows]
            return cols, [list(r) for r in zip(*vals)]
        return ["name", "value"], [[k, v] for k, v in rows.items()]
    rows = list(rows)
    if rows and all(isinstance(r, dict) for r in rows):
        cols = list(columns) if columns is not None else list(dict.fromkeys(k for r in rows for k in r))
        return [str(c) for c in cols], [[r.get(c, "") for c in cols] for r in rows]
    if columns is None:
        raise ValueError("a table given as a list of rows needs columns=")
    cols = [str(c) for c in columns]
    out = [list(r) for r in rows]
    if any(len(r) != len(cols) for r in out):
        raise ValueError(f"every row must have {len(cols)} entries (columns={cols})")
    return cols, out


class Report:
    """An HTML report assembled in order.

    Parameters
    ----------
    title : str

    Examples
    --------
    >>> rep = Report("Shell PCA on FAUST")                                  # doctest: +SKIP
    >>> rep.add_image(img, "mean and first modes")
    >>> rep.add_table({"compactness@3": 0.91}, "metrics")
    >>> rep.add_plot(viewer.plot_curves({"shell": y}), "generalisation")
    >>> rep.write("results/faust")          # results/faust/report.html + PNGs
    """

    def __init__(self, title: str):
        self.title = str(title)
        self._items: list[tuple] = []
        self._n_img = 0

    def __len__(self) -> int:
        return len(self._items)

    def _name(self, name: str | None) -> str:
        self._n_img += 1
        stem = name if name else f"figure_{self._n_img:03d}"
        stem = "".join(c if c.isalnum() or c in "-_." else "_" for c in Path(stem).stem)
        return stem + ".png"

    def add_heading(self, text: str) -> "Report":
        """A section heading."""
        self._items.append(("heading", str(text)))
        return self

    def add_text(self, text: str, heading: str | None = None) -> "Report":
        """A paragraph (plain text, escaped; blank lines separate paragraphs)."""
        if heading:
            self.add_heading(heading)
        self._items.append(("text", str(text)))
        return self

    def add_image(self, image, caption: str | None = None, name: str | None = None) -> "Report":
        """An image: an ``(H, W, 3|4)`` uint8 array (saved as PNG on write) or an existing file.

        Parameters
        ----------
        image : ndarray or str or Path
        caption : str, optional
        name : str, optional
            File name for an array (default ``figure_NNN.png``).
        """
        if isinstance(image, (str, Path)):
            p = Path(image)
            if not p.is_file():
                raise FileNotFoundError(f"image file not found: {p}")
            self._items.append(("file", p, caption))
            return self
        arr = np.asarray(image)
        if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.dtype != np.uint8:
            raise ValueError(f"image must be an (H, W, 3|4) uint8 array or a path, got {arr.shape} {arr.dtype}")
        self._items.append(("png", self._name(name), _png_bytes(arr), caption))
        return self

    def add_plot(self, fig, caption: str | None = None, name: str | None = None, dpi: int = 110) -> "Report":
        """A matplotlib figure, rasterised to PNG now (the figure can be changed or closed after)."""
        if not hasattr(fig, "savefig"):
            raise ValueError(f"fig must be a matplotlib Figure, got {type(fig).__name__}")
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=dpi)
        self._items.append(("png", self._name(name), buf.getvalue(), caption))
        return self

    def add_table(self, rows, caption: str | None = None, columns=None) -> "Report":
        """A table.

        Parameters
        ----------
        rows : list of dicts (one per row), a dict name -> scalar (two columns), a dict
            column -> equal-length list, or a list of lists with ``columns``.
        caption : str, optional
        columns : list of str, optional
            Column order (list of dicts) or header (list of lists).
        """
        cols, body = _normalise_table(rows, columns)
        self._items.append(("table", cols, body, caption))
        return self

    def to_html(self, image_names: dict | None = None) -> str:
        """The HTML text (image sources relative to the report folder)."""
        parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(self.title)}"
                 f"</title><style>{_CSS}</style></head><body><h1>{html.escape(self.title)}</h1>"]
        for k, item in enumerate(self._items):
            kind = item[0]
            if kind == "heading":
                parts.append(f"<h2>{html.escape(item[1])}</h2>")
            elif kind == "text":
                for para in item[1].split("\n\n"):
                    parts.append(f"<p>{html.escape(para)}</p>")
            elif kind in ("png", "file"):
                src = (image_names or {}).get(k, item[1] if kind == "png" else item[1].name)
                cap = item[-1]
                parts.append(f"<figure><img src='{html.escape(str(src))}' alt='{html.escape(cap or src)}'>"
                             + (f"<figcaption>{html.escape(cap)}</figcaption>" if cap else "") + "</figure>")
            elif kind == "table":
                _, cols, body, cap = item
                head = "".join(f"<th>{html.escape(c)}</th>" for c in cols)
                rows = "".join("<tr>" + "".join(_cell(v) for v in r) + "</tr>" for r in body)
                parts.append((f"<p><b>{html.escape(cap)}</b></p>" if cap else "")
                             + f"<table><tr>{head}</tr>{rows}</table>")
        parts.append("</body></html>")
        return "\n".join(parts)

    def write(self, directory, filename: str = "report.html") -> Path:
        """Write the report and its images into ``directory`` (created if needed).

        Images are written first, each atomically; the HTML file is renamed into place last.

        Returns
        -------
        Path
            The HTML file.
        """
        d = Path(directory)
        d.mkdir(parents=True, exist_ok=True)
        names: dict[int, str] = {}
        used: set[str] = set()
        for k, item in enumerate(self._items):
            if item[0] == "png":
                name = item[1]
                while name in used:
                    name = Path(name).stem + "_1.png"
                used.add(name)
                _atomic_write_bytes(d / name, item[2])
                names[k] = name
            elif item[0] == "file":
                src = item[1].resolve()
                if src.parent == d.resolve():
                    names[k] = src.name
                else:
                    name = src.name
                    while name in used or (d / name).exists():
                        name = f"{Path(name).stem}_1{src.suffix}"
                    fd, tmp = tempfile.mkstemp(prefix=f".{name}.", dir=d)
                    os.close(fd)
                    shutil.copyfile(src, tmp)
                    os.replace(tmp, d / name)
                    names[k] = name
                used.add(names[k])
        out = d / filename
        _atomic_write_bytes(out, self.to_html(names).encode("utf-8"))
        return out


def _flatten(obj, prefix: str = "") -> dict:
    out = {}
    for k, v in obj.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict):
            out.update(_flatten(v, key + "."))
        else:
            out[key] = v
    return out


def _add_json(rep: Report, path: Path) -> None:
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"could not read JSON {path}: {exc}") from exc
    if isinstance(data, list) and data and all(isinstance(r, dict) for r in data):
        rep.add_table([_flatten(r) for r in data], path.name)
        return
    if isinstance(data, dict):
        flat = _flatten(data)
        scalars = {k: v for k, v in flat.items() if not isinstance(v, (list, dict))}
        lists = {k: v for k, v in flat.items() if isinstance(v, list)}
        if scalars:
            rep.add_table(scalars, path.name)
        for k, v in lists.items():
            if v and all(isinstance(r, dict) for r in v):
                rep.add_table([_flatten(r) for r in v], f"{path.name}: {k}")
            elif v and all(isinstance(x, (int, float)) for x in v) and len(v) <= 200:
                rep.add_table({"index": list(range(len(v))), k: v}, f"{path.name}: {k}")
            else:
                rep.add_text(f"{k}: {json.dumps(v)[:2000]}")
        return
    rep.add_text(f"{path.name}: {json.dumps(data)[:2000]}")


def _add_csv(rep: Report, path: Path, max_rows: int = 200) -> None:
    with open(path, newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        rep.add_text(f"{path.name}: empty")
        return
    header, body = rows[0], rows[1:]
    width = len(header)
    body = [(r + [""] * width)[:width] for r in body]
    cap = path.name if len(body) <= max_rows else f"{path.name} (first {max_rows} of {len(body)} rows)"
    conv = [[_num(x) for x in r] for r in body[:max_rows]]
    rep.add_table(conv, cap, columns=header)


def _num(x: str):
    try:
        return int(x)
    except ValueError:
        try:
            return float(x)
        except ValueError:
            return x


def build_report(results_dir, title: str | None = None, filename: str = "report.html") -> Path:
    """Build ``results_dir/report.html`` from the ``*.png``, ``*.json`` and ``*.csv`` files in it.

    Parameters
    ----------
    results_dir : str or Path
        Folder an experiment wrote (top level only; files are taken in name order).
    title : str, optional
        Default: the folder's name.

    Returns
    -------
    Path
        The HTML file.

    Raises
    ------
    FileNotFoundError
        When ``results_dir`` is not a folder.
    ValueError
        When it holds none of those files or a JSON file cannot be parsed.
    """
    d = Path(results_dir)
    if not d.is_dir():
        raise FileNotFoundError(f"results folder not found: {d}")
    pngs = sorted(p for p in d.glob("*.png") if not p.name.startswith("."))
    jsons = sorted(p for p in d.glob("*.json") if not p.name.startswith("."))
    csvs = sorted(p for p in d.glob("*.csv") if not p.name.startswith("."))
    if not (pngs or jsons or csvs):
        raise ValueError(f"results folder {d} has no .png, .json or .csv file to report")
    rep = Report(title or d.resolve().name)
    if jsons or csvs:
        rep.add_heading("Metrics")
        for p in jsons:
            _add_json(rep, p)
        for p in csvs:
            _add_csv(rep, p)
    if pngs:
        rep.add_heading("Figures")
        for p in pngs:
            rep.add_image(p, p.stem.replace("_", " "))
    logger.info("report from %d images, %d JSON, %d CSV files", len(pngs), len(jsons), len(csvs))
    return rep.write(d, filename)
