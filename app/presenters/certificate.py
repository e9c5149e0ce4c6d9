"""A run's calibration certificate for the pages and the API: read, build, render.

    cert = load_certificate(db, run_id)        # Certificate | NoCertificate; None: no run
    html = certificate_html(request, cert)     # templates/certificate.html
    pdf = certificate_pdf(request, cert)       # that same HTML laid out by app.presenters.pdf

The certificate itself is `station.certificate.certificate` of the run's record (the
MES record), the verdict table stored with its coefficient set and the digest of its
recording; this module only reads those through the store and renders them.
"""

from __future__ import annotations

from fastapi import Request

from app.presenters.pdf import PdfRenderer
from station.certificate import Certificate, NoCertificate, certificate
from station.mes.records import run_record
from station.recording import RecordingError
from station.states import RunStatus
from station.store import Database, utcnow
from station.store import runs as store_runs
from station.store.recordings import recording_digest
from station.store.stored_run import StoredRunDataError


def load_certificate(db: Database, run_id: int) -> Certificate | NoCertificate | None:
    with db.read() as conn:
        record = run_record(conn, run_id)
    if record is None:
        return None
    table = store_runs.solved_verdicts(db, run_id) if record["coefficient_set"] else None
    if record["status"] != RunStatus.FINISHED or table is None:
        return certificate(record, table)
    note = ""
    try:
        digest = recording_digest(db, run_id)
    except (StoredRunDataError, RecordingError) as e:
        digest, note = None, f"the stored raw data do not make a recording: {e}"
    return certificate(record, table, recording=digest, recording_note=note)


def certificate_html(request: Request, cert: Certificate | NoCertificate) -> str:
    return request.app.state.templates.render_string(request, "certificate.html", {
        "cert": cert if isinstance(cert, Certificate) else None,
        "missing": cert if isinstance(cert, NoCertificate) else None,
        "printed_at": utcnow(), "pdf_name": pdf_filename(cert),
    })


def certificate_pdf(request: Request, cert: Certificate) -> bytes:
    """Raises app.presenters.pdf.PdfUnavailable when this machine cannot make PDFs."""
    renderer: PdfRenderer = request.app.state.pdf
    return renderer.render(certificate_html(request, cert))


def pdf_filename(cert: Certificate | NoCertificate) -> str:
    return f"{cert.serial}-run{cert.run_id}-certificate.pdf"
