"""Open a report in headless Chromium: missing images, console errors, and a screenshot.

Uses Debian's ``chromium`` (``/usr/bin/chromium``, installed by ``make setup``) driven by
playwright; playwright's own browser download is never used.

Run as ``python -m slscan.report.browser REPORT.html [SCREENSHOT.png]``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from ..errors import SlscanError

ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def chromium_path() -> str | None:
    for name in ("chromium", "chromium-browser"):
        p = shutil.which(name)
        if p:
            return p
    return None


def check_page(html: Path, screenshot: Path | None = None, size=(1400, 1000)) -> dict:
    """Load ``html`` and report what a person would see go wrong.

    Returns
    -------
    dict with ``images`` (count), ``broken`` (src of images that did not load),
    ``console_errors``, ``failed_requests`` and ``sections`` (ids of the page's sections).
    """
    exe = chromium_path()
    if exe is None:
        raise SlscanError("chromium is not installed (make setup installs Debian's chromium)")
    from playwright.sync_api import sync_playwright

    html = Path(html).resolve()
    if not html.is_file():
        raise SlscanError(f"{html}: no report here (run the pipeline first)")
    errors, failed = [], []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=ARGS)
        try:
            page = browser.new_page(viewport={"width": size[0], "height": size[1]})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: failed.append(r.url))
            page.goto(html.as_uri())
            page.wait_for_load_state("load")
            broken = page.evaluate("() => Array.from(document.images)"
                                   ".filter(i => !(i.complete && i.naturalWidth > 0)).map(i => i.src)")
            n_images = page.evaluate("() => document.images.length")
            sections = page.evaluate("() => Array.from(document.querySelectorAll('section')).map(s => s.id)")
            if screenshot is not None:
                page.screenshot(path=str(screenshot), full_page=True)
        finally:
            browser.close()
    return {"images": n_images, "broken": broken, "console_errors": errors,
            "failed_requests": failed, "sections": sections}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        print("usage: python -m slscan.report.browser REPORT.html [SCREENSHOT.png]", file=sys.stderr)
        return 2
    try:
        res = check_page(Path(argv[0]), Path(argv[1]) if len(argv) > 1 else None)
    except SlscanError as e:
        print(f"report check: {e}", file=sys.stderr)
        return 1
    bad = res["broken"] or res["console_errors"] or res["failed_requests"]
    print(f"{argv[0]}: {res['images']} images, {len(res['broken'])} missing, "
          f"{len(res['console_errors'])} console errors" + (f"; screenshot {argv[1]}" if len(argv) > 1 else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
