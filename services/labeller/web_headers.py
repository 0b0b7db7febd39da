"""Security headers of the labelling app: a Content-Security-Policy that allows exactly the page's own
inline script and style (by hash), no framing, no MIME sniffing, no referrer."""

from __future__ import annotations

import base64
import hashlib
import re

_INLINE = re.compile(r"<(script|style)>(.*?)</\1>", re.DOTALL)

COMMON = {
    "X-Frame-Options": "DENY",
    "X-Content-Type-Options": "nosniff",
    "Referrer-Policy": "no-referrer",
    "Cross-Origin-Opener-Policy": "same-origin",
}
# API answers (JSON, clips) are never documents to run anything in.
API_CSP = "default-src 'none'; frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
# FastAPI's /docs and /redoc pages load their bundles from jsDelivr and start them with an inline script.
DOCS_CSP = ("default-src 'none'; script-src https://cdn.jsdelivr.net 'unsafe-inline'; "
            "style-src https://cdn.jsdelivr.net https://fonts.googleapis.com 'unsafe-inline'; "
            "font-src https://fonts.gstatic.com; img-src 'self' data: https://fastapi.tiangolo.com "
            "https://cdn.redoc.ly; connect-src 'self'; worker-src blob:; frame-ancestors 'none'; base-uri 'none'")


def _sha256(text: str) -> str:
    return "'sha256-" + base64.b64encode(hashlib.sha256(text.encode()).digest()).decode() + "'"


def page_csp(html: str) -> str:
    """The policy for the labelling page: its inline <script> and <style> blocks by hash, clips and
    API calls from this origin, clips played from the blob: URLs the page makes of them."""
    hashes: dict[str, list[str]] = {"script": [], "style": []}
    for tag, body in _INLINE.findall(html):
        hashes[tag].append(_sha256(body))
    script = " ".join(hashes["script"]) or "'none'"
    style = " ".join(hashes["style"]) or "'none'"
    return (f"default-src 'none'; script-src {script}; style-src {style}; img-src 'self' data:; "
            "media-src 'self' blob:; connect-src 'self' blob:; base-uri 'none'; form-action 'none'; "
            "frame-ancestors 'none'")


def headers_for(path: str, page_policy: str, docs_paths: tuple[str, ...]) -> dict[str, str]:
    if path == "/":
        csp = page_policy
    elif path in docs_paths:
        csp = DOCS_CSP
    else:
        csp = API_CSP
    return {**COMMON, "Content-Security-Policy": csp}
