"""``dbff report RUN_DIR``: everything a pipeline run produced, on one static page a person can read.

Reads the folder layout of ``dbff demo`` (see :mod:`dbff.demo`) and of the commands it runs:

* ``eval/table1.md``: Table I (map completion);
* ``pred/<model>/panels_*.png``: input / prediction / label panels per model, and
  ``pred/<model>/uncertainty_*.png`` with ``calibration/[<model>/]calibration.md`` (``dbff
  calibrate``) for models with the uncertainty head;
* ``costmap/table2.md`` or ``costmap/<folder>/table2.md``: Table II (downstream costmap), when
  the costmap stage ran;
* ``cluster/clusters.{json,md,png}`` or ``cluster/<model>/clusters.*``: stage-wise clustering
  (:mod:`dbff.downstream.clustering`);
* ``show/``: the data pictures of ``dbff show`` (panels with the truth, native-resolution zooms,
  the density-vs-range profile and its summary, the attribution comparison);
* ``timings.json`` / ``timings.md``: seconds per stage;
* ``config.yaml``, ``train/<model>/config.yaml`` (and those of the cluster and costmap stages):
  the effective configs; and the versions of Python, the platform, dbff and its main libraries;

and writes ``RUN_DIR/report/index.html`` and ``RUN_DIR/report/report.md``, with every picture
copied under ``RUN_DIR/report/img/`` (same relative path as in the run folder), so the report
folder opens offline on its own: no CDN, no JavaScript, styles inline. A part the run did not
produce becomes a short section saying so and which file was expected, never an error.
"""

from __future__ import annotations

import functools
import html
import json
import logging
import os
import platform
import re
import shutil
import sys
import time
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from urllib.parse import quote

import yaml

from dbff.config import atomic_temp, atomic_write_text
from dbff.errors import InputError

log = logging.getLogger(__name__)

REPORT_DIR = "report"
IMG_DIR = "img"


@dataclass
class Block:
    """One piece of a section: ``kind`` is ``md`` (Markdown text: headings, lists, pipe tables),
    ``img`` (``text`` = path relative to the report folder, ``caption``), ``pre`` (verbatim text,
    e.g. a YAML file, shown folded under ``caption``) or ``missing`` (what was not run)."""

    kind: str
    text: str
    caption: str = ""


@dataclass
class Section:
    title: str
    blocks: list[Block] = field(default_factory=list)
    anchor: str = ""


# ------------------------------------------------------------------------------ gathering


class _Gather:
    """Builds the sections of one run folder; copies pictures into the report folder."""

    def __init__(self, run_dir: Path, out: Path) -> None:
        self.run, self.out = run_dir, out
        self.images: list[Path] = []

    def image(self, src: Path, caption: str) -> Block:
        rel = src.relative_to(self.run)
        dst = self.out / IMG_DIR / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = atomic_temp(dst, suffix=src.suffix)
        os.close(fd)
        try:
            shutil.copyfile(src, tmp)
            os.replace(tmp, dst)
        finally:
            Path(tmp).unlink(missing_ok=True)
        self.images.append(dst)
        return Block("img", f"{IMG_DIR}/{quote(rel.as_posix())}", caption)

    def md_file(self, path: Path, title: str | None = None) -> Block:
        """A Markdown file, its headings demoted below the section's own; a first heading equal to
        the section's ``title`` is dropped (it would repeat it)."""
        text = path.read_text()
        first, _, rest = text.partition("\n")
        if title is not None and first.lstrip("# ").strip() == title:
            text = rest.lstrip("\n")
        return Block("md", re.sub(r"^(#+)", r"\1##", text, flags=re.M))

    def json(self, path: Path) -> dict:
        """A JSON file of the run folder; a damaged one is a one-line error naming it."""
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, ValueError) as e:
            raise InputError(f"{path}: not readable JSON ({type(e).__name__}: {str(e)[:120]}); rerun the command that "
                             "wrote it, or remove it to leave that part out of the report") from None
        if not isinstance(data, dict):
            raise InputError(f"{path}: expected a JSON object, got {type(data).__name__}")
        return data

    def missing(self, what: str, expected: str, how: str) -> Block:
        return Block("missing", f"{what} was not run: no `{expected}` in this folder ({how}).")

    def timings(self) -> Section:
        s = Section("Time per stage", anchor="timings")
        md, js = self.run / "timings.md", self.run / "timings.json"
        if md.is_file():
            s.blocks.append(self.md_file(md))
        elif js.is_file():
            data = self.json(js)
            rows = [f"| {k} | {v} |" for k, v in data.get("stages_s", {}).items()]
            s.blocks.append(Block("md", "\n".join(["| stage | seconds |", "|---|---:|", *rows,
                                                   f"| **total** | **{data.get('total_s', '')}** |"])))
        else:
            s.blocks.append(self.missing("Timing", "timings.json", "written by `dbff demo`"))
        return s

    def verdict(self) -> Section:
        """The headline: which model is best, and whether each beats the NN fill (with intervals)."""
        from dbff.evaluation.table1 import headline

        s = Section("Verdict", anchor="verdict")
        path = self.run / "eval" / "table1.json"
        if path.is_file():
            try:
                s.blocks.append(Block("md", headline(self.json(path))))
            except (KeyError, TypeError, AttributeError, IndexError, ValueError, StopIteration) as e:
                if isinstance(e, InputError):
                    raise
                raise InputError(f"{path}: not the table1.json `dbff evaluate` writes ({type(e).__name__} {e}); "
                                 "rerun it") from None
            note = self.demo_note()
            if note:
                s.blocks.append(Block("md", note))
        else:
            s.blocks.append(self.missing("Evaluation", "eval/table1.json", "`dbff evaluate CKPT... --data STORE --out eval`"))
        return s

    def demo_note(self) -> str | None:
        """For a `dbff demo` folder: how briefly its models trained, and where real numbers are."""
        cfg = self.run / "config.yaml"
        try:
            data = yaml.safe_load(cfg.read_text()) if cfg.is_file() else None
        except (OSError, yaml.YAMLError):
            return None
        if not isinstance(data, dict) or data.get("command") != "dbff demo":
            return None
        steps = (data.get("train") or {}).get("max_steps")
        return (f"These models trained {steps} steps each (the demo's schedule: minutes on a CPU), so the verdict shows "
                "the pipeline working, not what the models can do. The numbers of models trained to a plateau, with "
                "intervals over independent worlds and training seeds, are the quality benchmark's results, published "
                "with dbff's source.")

    def table1(self) -> Section:
        s = Section("Table I: map completion", anchor="table1")
        path = self.run / "eval" / "table1.md"
        s.blocks.append(self.md_file(path, s.title) if path.is_file()
                        else self.missing("Evaluation", "eval/table1.md", "`dbff evaluate CKPT... --data STORE --out eval`"))
        plot = self.run / "eval" / "mae_by_range.png"
        if plot.is_file():
            s.blocks.append(self.image(plot, "MAE by forward distance, every method (baselines dashed)"))
        return s

    def ablations(self) -> Section | None:
        """``dbff ablate`` outputs anywhere under the run folder (none: no section)."""
        found = sorted(self.run.glob("**/ablation.md"))
        found = [p for p in found if self.out not in p.parents]
        if not found:
            return None
        s = Section("Ablations: what each model part contributes", anchor="ablations")
        for p in found:
            s.blocks.append(Block("md", f"From `{p.parent.relative_to(self.run)}`:"))
            s.blocks.append(self.md_file(p))
        return s

    def panels(self) -> Section:
        s = Section("Predictions: input / prediction / label", anchor="panels")
        found = sorted((self.run / "pred").glob("*/panels_*.png")) if (self.run / "pred").is_dir() else []
        for p in found:
            s.blocks.append(self.image(p, f"{p.parent.name}: {p.stem.replace('_', ' ')}"))
        if not found:
            s.blocks.append(self.missing("Prediction", "pred/<model>/panels_*.png",
                                         "`dbff predict CKPT --data STORE --out pred/<model>`"))
        return s

    def uncertainty(self) -> Section | None:
        """The uncertainty pictures of ``dbff predict`` (models with the head) and the tables and
        sparsification curves of ``dbff calibrate`` under ``calibration/``; no section without them."""
        pics = sorted((self.run / "pred").glob("*/uncertainty_*.png")) if (self.run / "pred").is_dir() else []
        base = self.run / "calibration"
        cals = sorted({*base.glob("calibration.md"), *base.glob("*/calibration.md")}) if base.is_dir() else []
        if not pics and not cals:
            return None
        s = Section("Uncertainty: the per-cell Laplace scale and its calibration", anchor="uncertainty")
        for md in cals:
            s.blocks.append(self.md_file(md))
            curve = md.parent / "sparsification.png"
            if curve.is_file():
                s.blocks.append(self.image(curve, f"{md.parent.relative_to(self.run)}: sparsification"))
        for pic in pics:
            s.blocks.append(self.image(pic, f"{pic.parent.name}: {pic.stem.replace('_', ' ')}"))
        return s

    def table2(self) -> Section:
        s = Section("Table II: downstream costmap", anchor="table2")
        base = self.run / "costmap"
        found = sorted({*base.glob("table2.md"), *base.glob("*/table2.md"), *base.glob("*/table2_own.md")}) if base.is_dir() else []
        s.blocks += [self.md_file(p) for p in found] or [
            self.missing("The costmap stage", "costmap/table2.md", "`dbff costmap train` then `dbff costmap evaluate --out costmap`")]
        return s

    def clustering(self) -> Section:
        s = Section("Stage-wise feature clustering", anchor="clustering")
        base = self.run / "cluster"
        found = sorted({*base.glob("clusters.json"), *base.glob("*/clusters.json")}) if base.is_dir() else []
        for js in found:
            folder = js.parent
            data = self.json(js)
            verdict = _ari_verdict(data)
            if verdict:
                s.blocks.append(Block("md", verdict))
            if (folder / "clusters.md").is_file():
                s.blocks.append(self.md_file(folder / "clusters.md"))
            if (folder / "clusters.png").is_file():
                s.blocks.append(self.image(folder / "clusters.png", f"{data.get('model', folder.name)}: k-means clusters "
                                           "per encoder stage (rows: input, label, reconstruction)"))
        if not found:
            s.blocks.append(self.missing("Clustering", "cluster/clusters.json", "`dbff cluster CKPT --data STORE --out cluster`"))
        return s

    def data(self) -> Section:
        s = Section("The data: density versus range, attribution", anchor="data")
        show = self.run / "show"
        if not show.is_dir():
            s.blocks.append(self.missing("`dbff show`", "show/", "`dbff show STORE --out show`"))
            return s
        prof = show / "range_profile.json"
        if prof.is_file():
            summary = self.json(prof).get("summary", {})
            if summary:
                rows = [f"| {k} | {_fmt(v)} |" for k, v in summary.items()]
                s.blocks.append(Block("md", "\n".join(["| range profile summary | value |", "|---|---:|", *rows])))
        captions = {"range_profile": "observed fraction and error against the truth versus forward distance",
                    "attribution": "the same stereo points rasterised with Avg, IDW-Avg and Closest",
                    "panels": "input / label / truth", "zoom": "native-resolution crops near and far"}
        pictures = sorted(show.glob("*.png"), key=lambda p: (list(captions).index(_kind(p)) if _kind(p) in captions
                                                             else len(captions), p.name))
        for p in pictures:
            s.blocks.append(self.image(p, f"{p.stem.replace('_', ' ')}: {captions.get(_kind(p), '')}".rstrip(": ")))
        if not pictures and not prof.is_file():
            s.blocks.append(self.missing("`dbff show`", "show/*.png", "`dbff show STORE --out show`"))
        return s

    def configs(self) -> Section:
        s = Section("Configurations", anchor="configs")
        paths = [self.run / "config.yaml", *sorted(self.run.glob("train/*/config.yaml")),
                 *sorted(self.run.glob("cluster/**/config.yaml")), *sorted(self.run.glob("costmap/**/config.yaml")),
                 self.run / "show" / "config.yaml"]
        for p in paths:
            if p.is_file():
                s.blocks.append(Block("pre", p.read_text(), p.relative_to(self.run).as_posix()))
        if not s.blocks:
            s.blocks.append(self.missing("No stage", "config.yaml", "every dbff command writes its config next to its outputs"))
        return s


def _kind(p: Path) -> str:
    return p.stem.rsplit("_", 1)[0] if p.stem.rsplit("_", 1)[-1].isdigit() else p.stem


def _fmt(v) -> str:
    return f"{v:.4g}" if isinstance(v, float) else str(v)  # escaped with the rest of the Markdown


def _ari_verdict(data: dict) -> str:
    """One sentence per row: do stage-1 clusters of the trained encoder agree with the true classes
    better than raw channels and a random encoder? On one common cell set with a 95 % interval over
    samples where ``clusters.json`` has it (else on each row's observed cells, means only)."""
    vs = data.get("ari_common_vs") or {}
    if vs:
        lines = ["Stage-1 clusters against the true terrain classes: the trained encoder's ARI minus each baseline's, "
                 "per sample on the cells both input and label observed, mean and 95 % interval over "
                 f"{len(data.get('samples') or [])} samples:", ""]
        for row in ("input", "label", "reconstruction"):
            refs = vs.get(row, {})
            if not refs:
                continue
            parts = [f"{name} {d['value']:+.3f} [{d['ci'][0]:+.3f}, {d['ci'][1]:+.3f}]" for name, d in refs.items()]
            better = all(d["ci"][0] > 0 for d in refs.values())
            worse = [name for name, d in refs.items() if d["ci"][1] < 0]
            verdict = ("agrees better than all of them" if better else
                       f"agrees **worse** than {', '.join(worse)}" if worse else "is **not** shown to agree better than all")
            lines.append(f"- {row} row: trained − " + "; − ".join(parts) + f": the trained encoder {verdict}.")
        return "\n".join(lines)
    ari = data.get("ari_stage1") or {}
    if not {"trained", "raw-channels", "random-init"} <= set(ari):
        return ""
    n_km = len(((data.get("ari_kmeans_seeds") or {}).get("observed") or {}).get("trained") or [None])
    n_rnd = len((data.get("ari_random_seeds") or {}).get("observed") or [None])
    lines = [f"Stage-1 clusters against the true terrain classes (ARI on each row's observed cells; mean of "
             f"{n_km} k-means seed(s), random encoder: mean of {n_rnd}; one number each, no spread):", ""]
    for row in ("input", "label", "reconstruction"):
        if not all(row in ari[m] for m in ("trained", "raw-channels", "random-init")):
            continue
        t, raw, rnd = (ari[m][row] for m in ("trained", "raw-channels", "random-init"))
        met = t > raw and t > rnd
        lines.append(f"- {row} row: trained encoder **{t:.3f}**, raw input channels {raw:.3f}, randomly initialised "
                     f"encoder {rnd:.3f}: the trained encoder "
                     + ("agrees better than both." if met else "does **not** agree better than both."))
    return "\n".join(lines)


def versions() -> dict[str, str]:
    """Python, platform and the versions of dbff and its main libraries (from package metadata,
    so nothing heavy is imported)."""
    out = {"python": sys.version.split()[0], "platform": platform.platform()}
    for pkg in ("dbff", "torch", "lightning", "torchmetrics", "numpy", "scikit-learn", "zarr", "matplotlib"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    return out


def machine(run: Path) -> dict[str, str]:
    """The machine this report is written on (CPU model and extensions, ISA limit, torch threads)
    and the precision the run's stages used, as their configs record it."""
    from dbff import hardware

    out = {"cpu": hardware.cpu_model(), "cpu extensions": ", ".join(hardware.vector_extensions()) or "none known",
           "ISA limit": hardware.isa_limit() or "none"}
    try:
        import torch

        out["torch threads"] = str(torch.get_num_threads())
    except ImportError:  # pragma: no cover - torch is a dependency
        pass
    for path in [run / "config.yaml", *sorted(run.glob("train/*/config.yaml")), run / "eval" / "config.yaml"]:
        try:
            data = yaml.safe_load(path.read_text()) or {}
        except (OSError, yaml.YAMLError):
            continue
        if isinstance(data, dict) and data.get("precision"):
            rel = path.relative_to(run).as_posix()
            out[f"precision ({rel})" if rel != "config.yaml" else "precision"] = str(data["precision"])
    return out


# ------------------------------------------------------------------------------ writing


def write_report(run_dir: str | Path, out: str | Path | None = None) -> Path:
    """Gather ``run_dir`` into ``out`` (default ``run_dir/report``): ``index.html`` (returned) and
    ``report.md``, pictures copied under ``out/img``; see the module doc."""
    run = Path(run_dir).resolve()
    if not run.is_dir():
        raise InputError(f"{run}: not a folder (give the output folder of `dbff demo` or of the pipeline's commands)")
    out = Path(out) if out is not None else run / REPORT_DIR
    out.mkdir(parents=True, exist_ok=True)
    g = _Gather(run, out.resolve())
    sections = [g.verdict(), g.table1(), g.ablations(), g.panels(), g.uncertainty(), g.table2(), g.clustering(), g.data(), g.timings(),
                g.configs()]
    sections = [s for s in sections if s is not None]
    ver = {**machine(run), **versions()}
    sections.append(Section("Versions", [Block("md", "\n".join(["| | |", "|---|---|",
                                                                *(f"| {k} | {v} |" for k, v in ver.items())]))],
                            anchor="versions"))
    title = f"dbff report: {run.name}"
    stamp = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    atomic_write_text(out / "index.html", render_html(title, stamp, run, sections))
    atomic_write_text(out / "report.md", render_md(title, stamp, run, sections))
    log.info("wrote %s (%d pictures)", out / "index.html", len(g.images))
    return out / "index.html"


def render_md(title: str, stamp: str, run: Path, sections: list[Section]) -> str:
    """The report as Markdown (pictures linked relative to the report folder)."""
    parts = [f"# {title}", "", f"Run folder `{run}`, written {stamp}.", ""]
    for s in sections:
        parts += [f"## {s.title}", ""]
        for b in s.blocks:
            if b.kind == "img":
                parts += [f"![{b.caption}]({b.text})", "", f"*{b.caption}*", ""]
            elif b.kind == "pre":
                parts += [f"`{b.caption}`:", "", "```yaml", b.text.rstrip(), "```", ""]
            elif b.kind == "missing":
                parts += [f"> {b.text}", ""]
            else:
                parts += [b.text.rstrip(), ""]
    return "\n".join(parts)


_CSS = """
body { font-family: system-ui, -apple-system, 'Segoe UI', Roboto, sans-serif; margin: 0 auto; max-width: 1200px;
       padding: 1.5em; color: #222; line-height: 1.45; }
h1 { font-size: 1.6em; } h2 { border-bottom: 1px solid #ccc; padding-bottom: .2em; margin-top: 2em; }
h3, h4, h5 { margin-bottom: .3em; }
nav a { margin-right: 1em; }
table { border-collapse: collapse; margin: .8em 0; font-size: .9em; }
th, td { border: 1px solid #bbb; padding: .25em .6em; }
th { background: #f0f0f0; } td.num { text-align: right; font-variant-numeric: tabular-nums; }
figure { margin: 1em 0; } figure img { max-width: 100%; height: auto; border: 1px solid #ddd; }
figcaption { font-size: .85em; color: #555; }
pre { background: #f6f6f6; padding: .8em; overflow-x: auto; font-size: .8em; }
code { background: #f3f3f3; padding: 0 .2em; }
p.missing { background: #fff6e0; border-left: 4px solid #e0a000; padding: .5em .8em; }
"""


def render_html(title: str, stamp: str, run: Path, sections: list[Section]) -> str:
    """The report as one static HTML page (inline styles, relative image paths, no scripts)."""
    e = html.escape
    nav = " ".join(f'<a href="#{s.anchor}">{e(s.title)}</a>' for s in sections)
    body = [f"<h1>{e(title)}</h1>", f"<p>Run folder <code>{e(str(run))}</code>, written {e(stamp)}.</p>",
            f"<nav>{nav}</nav>"]
    for s in sections:
        body.append(f'<section id="{e(s.anchor)}"><h2>{e(s.title)}</h2>')
        for b in s.blocks:
            if b.kind == "img":
                body.append(f'<figure><img src="{e(b.text)}" alt="{e(b.caption)}" loading="eager">'
                            f"<figcaption>{e(b.caption)}</figcaption></figure>")
            elif b.kind == "pre":
                body.append(f"<details><summary><code>{e(b.caption)}</code></summary><pre>{e(b.text)}</pre></details>")
            elif b.kind == "missing":
                body.append(f'<p class="missing">{_inline(b.text)}</p>')
            else:
                body.append(markdown_to_html(b.text))
        body.append("</section>")
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>{e(title)}</title>\n"
            f"<style>{_CSS}</style>\n</head>\n<body>\n" + "\n".join(body) + "\n</body>\n</html>\n")


# ----------------------------------------------------------------------------------- Markdown

_NUM = re.compile(r"^[-+]?[\d.,]+(\s*(%|s|m|M|ms))?$|^-$")
"""A table cell that holds a number (with an optional unit), right-aligned in tabular figures."""


def _inline(text: str) -> str:
    """One line of inline Markdown (`code`, **bold**, *italic*), escaped."""
    return _markdown().renderInline(text)


@functools.cache
def _markdown():
    from markdown_it import MarkdownIt

    return MarkdownIt("commonmark", {"html": False}).enable("table")  # raw HTML in a .md file is shown, not run


def markdown_to_html(text: str) -> str:
    """The pipeline's ``.md`` files as HTML (CommonMark plus pipe tables, by markdown-it-py; raw
    HTML escaped). Body cells of right-aligned columns (``---:``) and body cells after the first
    that hold a number get the ``num`` class (right-aligned, tabular figures)."""
    md = _markdown()
    tokens = md.parse(text)
    col = 0
    for i, tok in enumerate(tokens):
        if tok.type == "tr_open":
            col = 0
        elif tok.type == "th_open":
            col += 1
        elif tok.type == "td_open":
            if "right" in (tok.attrGet("style") or "") or (col > 0 and _NUM.match(tokens[i + 1].content.strip())):
                tok.attrs.pop("style", None)
                tok.attrSet("class", "num")
            col += 1
    return md.renderer.render(tokens, md.options, {})
