"""The visit report: the signed note a clinic files for every visit, as PDF and as HTML.

Clinics keep a note of each session: who did what, how long, what happened. The report
holds, from the database (and the recordings History already reads): the subject's
code, the visit's number and dates, who acted (the audit log of the visit and its
trials), the bring-up (the zero, every direction check), every trial (kind, task,
speed, walking time, state, faults, updates, the label-based errors), the subject's
progress across visits as a figure, the software version and the configuration's hash,
and a line to sign.

One content model (:class:`Heading`, :class:`Para`, :class:`Table`, :class:`Figure`)
is built once by :func:`report_blocks` and rendered twice, by :func:`render_html` and
:func:`render_pdf` (fpdf2, with matplotlib's DejaVu Sans so that "−", "·" and "°"
print), so the PDF and the HTML never say different things. Nothing here writes to the
database: ``hipexo report`` runs beside a server on the same data dir.
"""

from __future__ import annotations

import base64
import dataclasses
import hashlib
import html
import io
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from sqlalchemy import or_, select

from app.db import crud
from app.db.models import AuditLog, Trial
from controller.core.config import Config
from controller.recording.recorder import installed_version

if TYPE_CHECKING:
    from app.clinic.visits import TrialRow, VisitRow, Visits

MINUS = "\u2212"


class VisitReport(NamedTuple):
    """A visit's report: the PDF's bytes, the same text as HTML, the PDF's file name."""

    pdf: bytes
    html: str
    filename: str

    @property
    def html_filename(self) -> str:
        return self.filename.removesuffix(".pdf") + ".html"


@dataclass(frozen=True)
class Heading:
    text: str


@dataclass(frozen=True)
class Para:
    text: str


@dataclass(frozen=True)
class Table:
    header: tuple[str, ...]
    rows: tuple[tuple[str, ...], ...]
    #: Relative column widths (the PDF's; HTML lets the browser lay out).
    widths: tuple[int, ...]


@dataclass(frozen=True)
class Figure:
    png: bytes
    caption: str


Block = Heading | Para | Table | Figure


@dataclass(frozen=True)
class VisitFacts:
    """Everything the report says, read in one transaction (plus History's rows)."""

    subject_code: str
    visit: VisitRow
    visits: tuple[VisitRow, ...]
    summaries: dict[int, dict[str, Any]]
    audit: tuple[AuditLog, ...]
    software_version: str
    config_hash: str
    made_at: str


def signed(value: float, digits: int = 1) -> str:
    """A number with a real minus sign (U+2212), as the report prints numbers."""
    text = f"{value:.{digits}f}"
    return text.replace("-", MINUS)


def config_hash(cfg: Config | None) -> str:
    """The first 16 hex digits of the SHA-256 of the configuration (sorted JSON)."""
    if cfg is None or not dataclasses.is_dataclass(cfg):
        return "unknown"
    blob = json.dumps(dataclasses.asdict(cfg), sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def report_filename(subject_code: str, visit_number: int) -> str:
    return f"{subject_code}_visit{visit_number:02d}_report.pdf"


def gather(visits: Visits, session_id: int, cfg: Config | None) -> VisitFacts:
    """The visit's facts; :class:`~app.db.crud.NotFound` naming a visit that is not there."""
    with visits.sessions() as db:
        sess = crud.get_session(db=db, session_id=session_id)
        subject = crud.get_subject(db=db, subject_id=sess.subject_id)
        trials = crud.trials_for_session(db=db, session_id=session_id)
        ids = [t.id for t in trials]
        audit = tuple(
            db.scalars(
                select(AuditLog)
                .where(or_(AuditLog.session_id == session_id, AuditLog.trial_id.in_(ids)))
                .order_by(AuditLog.id)
            )
        )
        summaries = {t.id: _summary(t) for t in trials}
    history = tuple(visits.history(subject.id))
    visit = next(v for v in history if v.id == session_id)
    return VisitFacts(
        subject_code=subject.code,
        visit=visit,
        visits=history,
        summaries=summaries,
        audit=audit,
        software_version=installed_version(),
        config_hash=config_hash(cfg),
        made_at=datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
    )


def _summary(t: Trial) -> dict[str, Any]:
    return t.summary if isinstance(t.summary, dict) else {}


def build(visits: Visits, session_id: int, cfg: Config | None) -> VisitReport:
    """The visit's report (PDF, HTML, file name)."""
    facts = gather(visits, session_id, cfg)
    blocks = report_blocks(facts)
    title = f"Visit report: {facts.subject_code}, visit {facts.visit.number}"
    return VisitReport(
        pdf=render_pdf(title, blocks),
        html=render_html(title, blocks),
        filename=report_filename(facts.subject_code, facts.visit.number),
    )


# --------------------------------------------------------------------------- content


def report_blocks(facts: VisitFacts) -> list[Block]:
    v = facts.visit
    closed = f"closed {v.closed_at} UTC" if v.closed_at else "still open"
    blocks: list[Block] = [
        Para(
            f"Subject {facts.subject_code}. Visit {v.number} (visit id {v.id}), started "
            f"{v.started_at} UTC, {closed}. Replay buffer restored at the start: "
            f"{v.restored_bins} bins."
        ),
        Heading("Who acted"),
        _audit_table(facts.audit),
        Heading("Bring-up"),
        *_bringup_blocks(v),
        Heading("Trials"),
        *_trial_blocks(v.trials, facts.summaries),
        Heading("Progress across visits"),
        *_progress_blocks(facts.visits, v.id),
        Heading("Software"),
        Para(
            f"hipexo {facts.software_version}; configuration hash {facts.config_hash} "
            f"(SHA-256 of the configuration the report was made with); made {facts.made_at}."
        ),
        Heading("Signature"),
        Para("Clinician (name): ______________________________"),
        Para("Signature: ______________________________   Date: ______________"),
    ]
    return blocks


def _audit_table(entries: Sequence[AuditLog]) -> Block:
    if not entries:
        return Para("No entries in the audit log for this visit.")
    rows = tuple(
        (
            e.at.strftime("%Y-%m-%d %H:%M:%S"),
            e.action.replace("_", " "),
            e.actor + (f" ({e.client_addr})" if e.client_addr else ""),
            str(e.trial_id) if e.trial_id is not None else "",
            _detail(e.detail),
        )
        for e in entries
    )
    return Table(("Time (UTC)", "Action", "By", "Trial", "Detail"), rows, (26, 22, 30, 10, 62))


def _detail(detail: dict[str, Any] | None, limit: int = 90) -> str:
    if not detail:
        return ""
    text = ", ".join(
        f"{k.replace('_', ' ')} {_value(v)}" for k, v in detail.items() if v not in (None, "")
    )
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return signed(v, 2)
    return str(v)


def _bringup_blocks(v: VisitRow) -> list[Block]:
    b = v.bringup
    if b.zeroed and b.zero_left_deg is not None and b.zero_right_deg is not None:
        zero = (
            f"Zero: left {signed(b.zero_left_deg)}°, right {signed(b.zero_right_deg)}° "
            f"(standing encoder readings, {b.zeroed_at} UTC)."
        )
    else:
        zero = "Zero: not done in this visit."
    out: list[Block] = [Para(zero)]
    if not b.direction_checks:
        out.append(Para("Direction checks: none in this visit."))
        return out
    rows = tuple(
        (
            str(c.get("at", "")),
            str(c.get("side", "")),
            "agrees" if c.get("agrees") else "DOES NOT AGREE",
            signed(float(c["motion_deg"]), 1) + "°" if _finite(c.get("motion_deg")) else "",
        )
        for c in b.direction_checks
    )
    out.append(Table(("Direction check (UTC)", "Side", "Result", "Motion"), rows, (40, 20, 40, 20)))
    return out


def _finite(x: Any) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def faults_text(row: TrialRow, summary: dict[str, Any]) -> str:
    """The trial's fault and the motors' watchdog trips, each motor named, with counts."""
    parts = [row.fault] if row.fault else []
    device = _dict(summary.get("device"))
    by_side = _dict(_dict(device.get("summary")).get("watchdog_timeouts_by_side"))
    trips = {side: n for side, n in by_side.items() if isinstance(n, int) and n > 0}
    total = device.get("watchdog_trips")
    if trips:
        named = ", ".join(f"{side} motor {n}" for side, n in trips.items())
        parts.append(f"motor watchdog trips: {named}")
    elif isinstance(total, int) and total > 0:
        parts.append(f"motor watchdog trips: {total}")
    return "; ".join(parts) if parts else "none"


def _dict(x: Any) -> dict[str, Any]:
    return x if isinstance(x, dict) else {}


def _num(x: float | int | None, digits: int = 1) -> str:
    return signed(float(x), digits) if x is not None and math.isfinite(x) else "–"


def _trial_blocks(trials: Sequence[TrialRow], summaries: dict[int, dict[str, Any]]) -> list[Block]:
    if not trials:
        return [Para("No trials in this visit.")]
    rows = tuple(
        (
            str(t.id),
            t.kind,
            t.task.value,
            f"{t.speed_mps:g} m/s" + (f", {signed(t.incline_deg, 0)}°" if t.incline_deg else ""),
            _num(t.duration_s),
            t.state.value,
            faults_text(t, summaries.get(t.id, {})),
            str(t.updates) if t.updates is not None else "–",
            _num(t.label_phase_rmse_pct),
            _num(t.torque_label_rmse_nm, 2),
        )
        for t in trials
    )
    return [
        Table(
            (
                "Trial",
                "Kind",
                "Task",
                "Speed",
                "Walking (s)",
                "State",
                "Faults",
                "Updates",
                "Phase error vs labels (%)",
                "Torque error vs labels (N·m)",
            ),
            rows,
            (10, 18, 10, 16, 14, 18, 38, 14, 22, 22),
        ),
        Para(
            "Trial: History's trial number. Walking: the 100 Hz loop's ticks at its rate. "
            "Errors against the heel-strike labels: phase RMSE over the last 20 s; torque: "
            "the commanded torque against the profile at the labelled phase (none for a "
            "transparent trial, which commands no torque)."
        ),
    ]


def _progress_blocks(visits: Sequence[VisitRow], this_visit: int) -> list[Block]:
    rows = [(v.number, t) for v in visits for t in v.trials if t.plotted]
    if not rows:
        return [Para("No completed assisted trial yet: nothing to plot.")]
    png = progress_png(rows, this_visit)
    caption = (
        "Completed assisted trials of the subject, by History's trial number, marked by "
        "task; this visit's trials filled. Transparent, aborted and faulted trials are "
        "listed above, not plotted."
    )
    return [Figure(png, caption)]


def progress_png(rows: Sequence[tuple[int, TrialRow]], this_visit: int) -> bytes:
    """Two panels (phase and torque error against the labels) over the trial numbers."""
    from matplotlib.figure import Figure as MplFigure

    fig = MplFigure(figsize=(7.0, 3.4), dpi=120, layout="constrained")
    axes = fig.subplots(1, 2)
    markers = {"LG": "o", "RA": "^", "RD": "v", "SA": "s", "SD": "D"}
    series = (
        ("phase error vs labels (%)", "label_phase_rmse_pct"),
        ("torque error vs labels (N·m)", "torque_label_rmse_nm"),
    )
    ids = [t.id for _, t in rows]
    for ax, (label, column) in zip(axes, series, strict=True):
        for task in sorted({t.task.value for _, t in rows}):
            pts = [
                (t.id, getattr(t, column), t.session_id == this_visit)
                for _, t in rows
                if t.task == task
            ]
            pts = [(x, y, mine) for x, y, mine in pts if y is not None and math.isfinite(y)]
            if not pts:
                continue
            xs, ys, mine = zip(*pts, strict=True)
            faces = ["C0" if m else "white" for m in mine]
            ax.scatter(xs, ys, marker=markers.get(task, "o"), facecolors=faces,
                       edgecolors="C0", label=task, zorder=3)  # fmt: skip
        for number in sorted({n for n, _ in rows})[1:]:
            first = min(t.id for n, t in rows if n == number)
            ax.axvline(first - 0.5, color="0.7", lw=0.8)
            ax.annotate(f"visit {number}", (first - 0.5, 1.0), xycoords=("data", "axes fraction"),
                        fontsize=7, color="0.4", va="top", ha="left")  # fmt: skip
        ax.set_xticks(ids)
        ax.set_xlim(min(ids) - 0.7, max(ids) + 0.7)
        ax.set_xlabel("trial")
        ax.set_ylabel(label)
        ax.set_ylim(bottom=0.0, top=ax.get_ylim()[1] * 1.1)
        ax.grid(axis="y", color="0.9")
    # One key for both panels, outside them: it never covers a point.
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, title="task", fontsize=7, title_fontsize=7,
               loc="outside right upper")  # fmt: skip
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


# --------------------------------------------------------------------------- renderers


def render_html(title: str, blocks: Sequence[Block]) -> str:
    esc = html.escape
    out = [
        "<!doctype html>",
        '<html lang="en"><head><meta charset="utf-8">',
        f"<title>{esc(title)}</title>",
        "<style>body{font-family:sans-serif;max-width:60em;margin:2em auto;font-size:14px}"
        "table{border-collapse:collapse;margin:.5em 0}"
        "td,th{border:1px solid #bbb;padding:2px 6px;text-align:left;vertical-align:top}"
        "img{max-width:100%}</style></head><body>",
        f"<h1>{esc(title)}</h1>",
    ]
    for b in blocks:
        if isinstance(b, Heading):
            out.append(f"<h2>{esc(b.text)}</h2>")
        elif isinstance(b, Para):
            out.append(f"<p>{esc(b.text)}</p>")
        elif isinstance(b, Table):
            head = "".join(f"<th>{esc(h)}</th>" for h in b.header)
            body = "".join(
                "<tr>" + "".join(f"<td>{esc(c)}</td>" for c in row) + "</tr>" for row in b.rows
            )
            out.append(f"<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>")
        else:
            data = base64.b64encode(b.png).decode()
            out.append(
                f'<figure><img alt="{esc(b.caption)}" src="data:image/png;base64,{data}">'
                f"<figcaption>{esc(b.caption)}</figcaption></figure>"
            )
    out.append("</body></html>")
    return "\n".join(out)


def _font_dir() -> Path:
    import matplotlib

    return Path(matplotlib.get_data_path()) / "fonts" / "ttf"


def render_pdf(title: str, blocks: Sequence[Block]) -> bytes:
    from fpdf import FPDF

    pdf = FPDF(format="A4")
    pdf.set_title(title)
    pdf.set_creator("hipexo")
    fonts = _font_dir()
    pdf.add_font("DejaVu", "", str(fonts / "DejaVuSans.ttf"))
    pdf.add_font("DejaVu", "B", str(fonts / "DejaVuSans-Bold.ttf"))
    pdf.set_auto_page_break(auto=True, margin=15)
    pdf.add_page()
    pdf.set_font("DejaVu", "B", 15)
    pdf.multi_cell(0, 8, title, new_x="LMARGIN", new_y="NEXT")
    for b in blocks:
        if isinstance(b, Heading):
            pdf.ln(2)
            pdf.set_font("DejaVu", "B", 11)
            pdf.multi_cell(0, 6, b.text, new_x="LMARGIN", new_y="NEXT")
        elif isinstance(b, Para):
            pdf.set_font("DejaVu", "", 9)
            pdf.multi_cell(0, 5, b.text, new_x="LMARGIN", new_y="NEXT")
        elif isinstance(b, Table):
            pdf.set_font("DejaVu", "", 7)
            with pdf.table(col_widths=b.widths, line_height=4, first_row_as_headings=True) as t:
                for row in (b.header, *b.rows):
                    r = t.row()
                    for cell in row:
                        r.cell(cell)
            pdf.ln(1)
        else:
            pdf.image(io.BytesIO(b.png), w=pdf.epw)
            pdf.set_font("DejaVu", "", 8)
            pdf.multi_cell(0, 4, b.caption, new_x="LMARGIN", new_y="NEXT")
    return bytes(pdf.output())
