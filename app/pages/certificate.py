"""/runs/{id}/certificate: the calibration certificate of a run, as a page and as a PDF."""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.responses import HTMLResponse, Response

from app.middleware.auth import Engineer, database
from app.middleware.downloads import attachment
from app.middleware.errors import NotFound, ServiceUnavailable
from app.middleware.ids import PathId
from app.presenters.certificate import (
    certificate_html,
    certificate_pdf,
    load_certificate,
    pdf_filename,
)
from app.presenters.pdf import PdfUnavailable
from station.certificate import Certificate, NoCertificate

router = APIRouter(include_in_schema=False)


def _load(request: Request, run_id: int) -> Certificate | NoCertificate:
    cert = load_certificate(database(request), run_id)
    if cert is None:
        raise NotFound(f"There is no run {run_id}.")
    return cert


@router.get("/runs/{run_id}/certificate")
def certificate_page(request: Request, user: Engineer, run_id: PathId) -> Response:
    cert = _load(request, run_id)
    # A run without a result answers 404 with a page that says why there is none.
    status = 200 if isinstance(cert, Certificate) else 404
    return HTMLResponse(certificate_html(request, cert), status_code=status)


@router.get("/runs/{run_id}/certificate.pdf")
def certificate_pdf_download(request: Request, user: Engineer, run_id: PathId) -> Response:
    cert = _load(request, run_id)
    if isinstance(cert, NoCertificate):
        return HTMLResponse(certificate_html(request, cert), status_code=404)
    try:
        body = certificate_pdf(request, cert)
    except PdfUnavailable as e:
        raise ServiceUnavailable(
            f"This station cannot make PDF files: {e}. Meanwhile open "
            f"/runs/{run_id}/certificate and print it from the browser (it has a print "
            "style sheet for A4).", title="PDF not available") from e
    return Response(body, media_type="application/pdf", headers=attachment(pdf_filename(cert)))
