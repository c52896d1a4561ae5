"""The phone and tablet view (issue 23): Chromium against a live twin at four viewports.

- **390 x 844** (a phone): the θ/ref and e charts span the page's width and lie in the first
  screen, the run state, the alarms and E-STOP are inside the viewport, nothing scrolls
  sideways (``document.scrollingElement.scrollWidth <= innerWidth``), and the controls come
  below the charts: the page scrolls vertically to them, and Start, scrolled into view, is the
  element under its own centre (not covered by E-STOP's corner).
- **1024 x 768** (a tablet): nothing of the header is cut: every shown element of the header
  lies inside the viewport and none overflows its box (``scrollWidth <= clientWidth``).
- **1280 x 800** and **1920 x 1080** keep what they had: the same header check, the page does
  not scroll, the control panel fits beside the charts.

Before this change the phone layout was the desktop grid squeezed (1143 px wide, overflow
hidden: 42 px charts, no scrolling) and at 1024 px the loop-health and valve groups were
clipped to make room for E-STOP; both tests failed then. Screenshots of the four viewports go
to the test's tmp dir (and to ``artifacts/``): ``view-<w>x<h>.png``.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from conftest import LiveServer
from test_browser import ARTIFACTS, Page, browser, serve

__all__ = ["browser"]  # the fixture, imported for pytest

VIEWPORTS = [(390, 844), (1024, 768), (1280, 800), (1920, 1080)]


@pytest.fixture(scope="module")
def server() -> Iterator[LiveServer]:
    srv = serve()
    yield srv
    srv.stop()


def open_at(browser: Any, server: LiveServer, w: int, h: int) -> tuple[Any, Page]:
    ctx = browser.new_context(viewport={"width": w, "height": h})
    dash = Page(ctx.new_page(), server.base_url)
    dash.open()
    dash.wait("() => __pam.ring.length > 200")
    dash.wait("() => document.querySelectorAll('#sel-estop option').length > 0")
    dash.wait("() => document.getElementById('run-state').textContent !== '?'")
    # two frames: the ResizeObserver has sized the charts
    dash.js("() => new Promise(r => requestAnimationFrame(() => requestAnimationFrame(r)))")
    return ctx, dash


def shot(dash: Page, tmp_path: Path, w: int, h: int) -> Path:
    path = tmp_path / f"view-{w}x{h}.png"
    dash.page.screenshot(path=str(path))
    ARTIFACTS.mkdir(exist_ok=True)
    shutil.copy(path, ARTIFACTS / path.name)
    screens = Path("/work/screens")
    if screens.is_dir():
        shutil.copy(path, screens / path.name)
    return path


# Every shown element of the header: inside the viewport, and nothing overflowing its own box
# (an element that clips its content has scrollWidth > clientWidth).
HEADER_CUTS_JS = """() => {
  const W = innerWidth, H = innerHeight, out = [];
  const shown = (el) => el.getClientRects().length > 0
    && getComputedStyle(el).visibility !== 'hidden';
  for (const el of document.querySelectorAll('.topbar, .topbar *')) {
    if (!shown(el) || el.tagName === 'OPTION') continue;
    const r = el.getBoundingClientRect();
    const name = el.id ? '#' + el.id : el.tagName.toLowerCase() + '.' + el.className;
    if (r.width === 0 && r.height === 0) continue;
    if (r.left < -0.5 || r.top < -0.5 || r.right > W + 0.5 || r.bottom > H + 0.5)
      out.push(`${name} outside the viewport: ${JSON.stringify(r.toJSON())}`);
    // an alarm text longer than its box is cut with an ellipsis on purpose: the whole text is
    // its title and a tap expands it (test_browser_link.py)
    const whole = el.id === 'alarms' && el.title === el.textContent;
    if (!whole && el.scrollWidth > el.clientWidth + 1 && el.clientWidth > 0)
      out.push(`${name} cut: scrollWidth ${el.scrollWidth} > clientWidth ${el.clientWidth}`);
    if (el.scrollHeight > el.clientHeight + 1 && el.clientHeight > 0)
      out.push(`${name} cut: scrollHeight ${el.scrollHeight} > clientHeight ${el.clientHeight}`);
  }
  return out;
}"""

PHONE_JS = """() => {
  const W = innerWidth, H = innerHeight, out = [];
  const box = (id) => document.getElementById(id).getBoundingClientRect();
  const se = document.scrollingElement;
  if (se.scrollWidth > W) out.push(`scrolls sideways: scrollWidth ${se.scrollWidth} > ${W}`);
  for (const id of ['chart-theta', 'chart-e']) {
    const r = box(id);
    const cv = document.querySelector('#' + id + ' canvas').getBoundingClientRect();
    if (r.width < W - 20 || cv.width < W - 70)
      out.push(`${id} not full width: box ${r.width}, canvas ${cv.width} of ${W}`);
    if (r.left < 0 || r.right > W || r.top < 0 || r.bottom > H)
      out.push(`${id} not in the first screen: ${JSON.stringify(r.toJSON())}`);
    if (cv.height < 100) out.push(`${id} too flat: ${cv.height}px`);
  }
  for (const id of ['run-state', 'alarms', 'btn-estop', 'sel-estop', 'plant-badge']) {
    const r = box(id);
    if (!(r.width > 0) || r.left < 0 || r.top < 0 || r.right > W || r.bottom > H)
      out.push(`${id} outside the viewport: ${JSON.stringify(r.toJSON())}`);
  }
  const panel = document.querySelector('.panel').getBoundingClientRect();
  if (panel.top < box('chart-e').bottom - 1)
    out.push(`the controls are not below the charts (${panel.top})`);
  if (!(se.scrollHeight > H)) out.push(`the page does not scroll vertically (${se.scrollHeight})`);
  return out;
}"""

CONTROL_REACHED_JS = """(id) => new Promise(res => {
  const el = document.getElementById(id);
  el.scrollIntoView({block: 'center'});
  requestAnimationFrame(() => requestAnimationFrame(() => {
    const r = el.getBoundingClientRect();
    const hit = document.elementFromPoint(r.left + r.width / 2, r.top + r.height / 2);
    const se = document.scrollingElement;
    res({inside: r.top >= 0 && r.bottom <= innerHeight && r.left >= 0 && r.right <= innerWidth,
         hit: hit === el || el.contains(hit), scrolled: se.scrollTop, sideways: se.scrollWidth});
  }));
})"""


def test_phone_view_390x844(browser: Any, server: LiveServer, tmp_path: Path) -> None:
    ctx, dash = open_at(browser, server, 390, 844)
    try:
        path = shot(dash, tmp_path, 390, 844)
        misses = dash.js(PHONE_JS)
        for control in ("btn-start", "btn-apply", "btn-ref-apply", "btn-load-add"):
            r = dash.js(CONTROL_REACHED_JS, control)
            if not (r["inside"] and r["hit"] and r["scrolled"] > 0 and r["sideways"] <= 390):
                misses.append(f"{control} not reachable by scrolling: {r}")
        dash.page.screenshot(path=str(tmp_path / "view-390x844-controls.png"))
        assert not misses, f"phone view ({path}):\n" + "\n".join(misses)
        assert dash.problems == []
    finally:
        ctx.close()


@pytest.mark.parametrize(("w", "h"), VIEWPORTS[1:], ids=[f"{w}x{h}" for w, h in VIEWPORTS[1:]])
def test_header_uncut_and_one_screen(
    browser: Any, server: LiveServer, tmp_path: Path, w: int, h: int
) -> None:
    ctx, dash = open_at(browser, server, w, h)
    try:
        path = shot(dash, tmp_path, w, h)
        misses = dash.js(HEADER_CUTS_JS)
        size = dash.js(
            "() => { const d = document.scrollingElement, p = document.querySelector('.panel');"
            " return [d.scrollWidth, d.scrollHeight, p.scrollHeight, p.clientHeight,"
            " document.getElementById('chart-theta').getBoundingClientRect().width]; }"
        )
        if size[0] > w or size[1] > h:
            misses.append(f"the page scrolls: {size[:2]}")
        if w >= 1280 and size[2] > size[3]:
            misses.append(f"the control panel needs scrolling: {size[2:4]}")
        if size[4] < w / 2:
            misses.append(f"the charts are narrow: {size[4]}")
        assert not misses, f"{w}x{h} ({path}):\n" + "\n".join(misses)
        assert dash.problems == []
    finally:
        ctx.close()
