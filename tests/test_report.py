"""The HTML report: self-contained, well-formed enough to parse, and (if Chromium exists) renders."""

import html.parser
import os
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

from mocap_retrieval.transforms.metrics import evaluate_rankings
from mocap_retrieval.transforms.report import render_report


def synthetic_metrics(n_classes=12, per_class=8, seed=0):
    """Rankings with some signal: each clip has a class centre plus noise."""
    rng = np.random.default_rng(seed)
    names = ["phone", "jump", "punch", "bounce", "arm raise", "round walk", "side walk", "rope skip",
             "shoot", "badminton", "goose-step", "sit-down <&>"][:n_classes]
    labels = [names[i % n_classes] for i in range(n_classes * per_class)]
    x = np.array([names.index(l) for l in labels], float)[:, None] + rng.normal(size=(len(labels), 1)) * 1.2
    sources = ["hdm05" if i % 3 else "cmu" for i in range(len(labels))]
    rankings, dists, excluded = [], [], []
    for q in range(len(labels)):
        d = np.abs(x[:, 0] - x[q, 0])
        order = np.argsort(d, kind="stable")
        rankings.append(order.tolist())
        dists.append(d[order].tolist())
        excluded.append({q})
    qlabels = list(labels)
    qlabels[3] = None  # an unlabelled query
    return evaluate_rankings(rankings, qlabels, labels, clip_sources=sources, query_sources=sources,
                             query_ids=[f"clip-{i:03d}" for i in range(len(labels))], distances=dists,
                             excluded=excluded)


class _Checker(html.parser.HTMLParser):
    VOID = {"meta", "br", "img", "input", "link", "hr", "circle", "rect", "line", "polyline"}

    def __init__(self):
        super().__init__()
        self.stack, self.errors, self.tags = [], [], []

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        for k, v in attrs:
            if k in ("src", "href") or (v and ("http://" in v or "https://" in v) and k != "xmlns"):
                self.errors.append(f"external reference {k}={v}")
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_startendtag(self, tag, attrs):
        self.tags.append(tag)

    def handle_endtag(self, tag):
        if tag in self.VOID:
            return
        if not self.stack or self.stack[-1] != tag:
            self.errors.append(f"unbalanced </{tag}> (open: {self.stack[-3:]})")
        else:
            self.stack.pop()


def test_report_structure():
    m = synthetic_metrics()
    text = render_report(m, "Test <report>")
    assert text.startswith("<!DOCTYPE html>")
    assert "<script" not in text.lower()
    assert "Test &lt;report&gt;" in text
    assert "sit-down &lt;&amp;&gt;" in text and "sit-down <&>" not in text
    p = _Checker()
    p.feed(text)
    assert not p.errors, p.errors[:5]
    assert p.stack == [], p.stack
    for section in ('id="summary"', 'id="pr"', 'id="pr-class"', 'id="confusion"', 'id="classes"', 'id="worst"',
                    'id="excluded"'):
        assert section in text
    assert p.tags.count("svg") == 1 + 1 + 12 + 1  # PR, P@n, 12 per-class PR, confusion
    assert text.count("<polyline") >= 1 + 2 * 12
    assert f'{m["macro_map"]:.3f}' in text


def test_report_empty_metrics():
    m = evaluate_rankings([[0]], [None], ["a"])
    text = render_report(m, "empty")
    p = _Checker()
    p.feed(text)
    assert not p.errors and "no evaluated queries" in text


def _chromium():
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@pytest.mark.skipif(_chromium() is None, reason="no headless Chromium installed")
def test_report_renders_in_chromium():
    text = render_report(synthetic_metrics(), "Chromium render check")
    with tempfile.TemporaryDirectory() as tmp:
        page, png = os.path.join(tmp, "report.html"), os.path.join(tmp, "report.png")
        with open(page, "w", encoding="utf-8") as fh:
            fh.write(text)
        subprocess.run(
            [_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
             "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp}/profile",
             f"--screenshot={png}", "--window-size=1200,2000", f"file://{page}"],
            check=True, timeout=120, capture_output=True,
        )
        with open(png, "rb") as fh:
            head = fh.read(24)
        assert head[:8] == b"\x89PNG\r\n\x1a\n"
        width, height = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
        assert (width, height) == (1200, 2000)
        assert os.path.getsize(png) > 20_000  # a blank page compresses to a few kB
