"""PDF from a page's own HTML and print style sheet, with WeasyPrint.

    pdf = PdfRenderer(static_dir).render(html)      # bytes; raises PdfUnavailable

One implementation of a printed page: the PDF is the HTML page laid out for print by
WeasyPrint (CSS paged media, `@page` A4), with the same style sheets the browser uses.
WeasyPrint rather than driving a browser: it is a library (no browser process per PDF),
its layout of paged media is its whole purpose, and it reads nothing from outside the
station: the renderer serves `/static/...` from the station's own files and refuses every
other URL. WeasyPrint needs Pango (Debian: libpango-1.0-0, libpangoft2-1.0-0,
libharfbuzz-subset0 and a font, `make setup` installs them when run as root); without it
`PdfUnavailable` says what to install, and the HTML page still prints from a browser.
"""

from __future__ import annotations

import threading
from pathlib import Path
from typing import Any

#: Where the page's relative URLs point while WeasyPrint lays it out (never fetched).
BASE_URL = "http://station.invalid/"
INSTALL_HINT = ("install Pango and a font (Debian: apt-get install libpango-1.0-0 "
                "libpangoft2-1.0-0 libharfbuzz-subset0 fonts-dejavu-core, or `make setup` "
                "as root), then restart the station")


class PdfUnavailable(RuntimeError):
    """This machine cannot make PDFs; the message says why and what to install."""


def _load_weasyprint() -> Any:
    try:
        import weasyprint
    except ImportError as e:  # the Python package is missing
        raise PdfUnavailable(f"the PDF library WeasyPrint is not installed ({e}): "
                             "run `make setup` (pip install -e .)") from e
    except OSError as e:  # its system libraries are missing
        raise PdfUnavailable(f"WeasyPrint cannot load its system libraries ({e}): "
                             + INSTALL_HINT) from e
    return weasyprint


class PdfRenderer:
    """Makes PDFs of station pages, `slots` at a time (each takes a core for about a
    second; the rest wait their turn rather than slow a running calibration)."""

    def __init__(self, static_dir: Path, slots: int = 1) -> None:
        self.static_dir = Path(static_dir).resolve()
        self._slots = threading.BoundedSemaphore(slots)

    def render(self, html: str) -> bytes:
        weasyprint = _load_weasyprint()
        fetcher = _static_fetcher(self.static_dir)
        with self._slots:
            try:
                doc = weasyprint.HTML(string=html, base_url=BASE_URL, url_fetcher=fetcher)
                return bytes(doc.write_pdf())
            except OSError as e:  # Pango or a font failed while laying out
                raise PdfUnavailable(f"the PDF could not be laid out ({e}): "
                                     + INSTALL_HINT) from e


def _static_fetcher(static_dir: Path) -> Any:
    """A URL fetcher that serves the station's /static files and nothing else."""
    from weasyprint.urls import URLFetcher, URLFetcherResponse

    prefix = BASE_URL + "static/"

    class StaticOnly(URLFetcher):
        def fetch(self, url: str, headers: Any = None) -> URLFetcherResponse:
            if not url.startswith(prefix):
                raise ValueError(f"{url}: a printed page loads only the station's own files")
            path = (static_dir / url[len(prefix):].split("?")[0]).resolve()
            if not path.is_relative_to(static_dir) or not path.is_file():
                raise ValueError(f"{url}: no such station file")
            kind = "text/css" if path.suffix == ".css" else "application/octet-stream"
            return URLFetcherResponse(url, body=path.read_bytes(),
                                      headers={"Content-Type": kind})

    return StaticOnly()
