"""`explain report`: one static HTML page per run, <run_dir>/explain/report.html.

It makes the pictures (latent, imagine, tree, curves; unless told to only gather what exists) and
the episode video of `lucidzero play` (explain/play.mp4, an H.264 MP4 in a <video> element), and
puts them on one page with short captions on how to read each. Pictures are referenced by
relative paths beside the page, so the folder opens from disk (file://) with no server and can
be copied as a whole. A small inline script checks, once the page has loaded, that every picture
decoded, and records the result on <body> (data-images-ok="loaded/total", data-images-failed):
the tests read it from headless Chromium.
"""

from __future__ import annotations

import html
import json
import time
from collections.abc import Callable
from pathlib import Path

from explain.common import ExplainError, Loaded, explain_dir, note

SECTIONS = [
    ("latent", "Latent view (paper Fig. 1)", "latent.png", "latent.json",
     "Top: real observations from an episode played with this checkpoint. Below: what the VAE "
     "keeps of each, the decoder applied to the encoder's mean (the newest frame of the stack). "
     "Pixel runs add a map of the absolute error; state runs put both states into the simulator "
     "and add bars per state component. A blurred or empty reconstruction means the latent has "
     "not learned that part of the scene yet; MSE and PSNR are printed under each pair."),
    ("imagine", "Imagined trajectory (paper Fig. 2)", "imagine.png", "imagine.json",
     "The first frame stack (left column) is encoded once; from there the MDN-RNN predicts every "
     "later step under the actions really taken (titles: actuator values). Top row: the mixture "
     "mean; blue-framed rows below it: samples of the stochastic dynamics with different noise; "
     "bottom row: what really happened. Numbers under each column compare the mixture mean with "
     "the real frame; 'spread' is how much the samples disagree (the model's uncertainty), which "
     "should grow with the horizon."),
    ("tree", "Search tree (paper Fig. 3)", "tree.png", "tree.json",
     "The open-loop MCTS behind one decision, root on the left. Each node: action index and "
     "actuator values, N visits, V mean value, R mean reward; bigger dots were visited more. Red: "
     "the path with the highest return (discounted mean rewards plus the discounted value at its "
     "end), with the decoded latent of each of its nodes above it. Large searches are pruned to "
     "the most visited children; '+n pruned' says how much is hidden. The SVG version zooms "
     "without blur."),
    ("curves", "Test reward during training (paper Fig. 5)", "curves.png", "curves.json",
     "Greedy test episodes against learner updates (left) and environment steps (right). Solid: "
     "the maximum test return per evaluation (what the paper plots); dashed: the mean; band: "
     "min to max."),
]

VIDEO = ("play", "Episode video (lucidzero play)", "play.mp4", "play.json",
         "Greedy episodes with this checkpoint (no root noise, temperature 0), one frame per "
         "decision. Left to right: the simulator; what the VAE keeps of it (pixels: the decoded "
         "frame; state: the decoded state put back into the simulator); the played action per "
         "actuator; the search's root value (orange) and the network's value (blue) against the "
         "real discounted return from that step (black), and the predicted reward (orange) "
         "against the real one (black), so far; the search's most visited root candidates with "
         "their share of the visits, the played one in orange. Where orange and black part, the "
         "model is wrong about what comes next.")

# Checks every <img> once the page has loaded, and each <video> once its metadata loaded, and
# writes the results on <body> (data-videos="src:duration_s:WxH ...", data-videos-failed).
_CHECK_SCRIPT = """
window.addEventListener("error", function (e) {
  document.body.setAttribute("data-js-error", String(e.message || e));
});
document.addEventListener("DOMContentLoaded", function () {
  var ok = [], bad = [];
  function put() {
    document.body.setAttribute("data-videos", ok.join(" "));
    document.body.setAttribute("data-videos-failed", bad.join(" "));
  }
  Array.prototype.forEach.call(document.querySelectorAll("video"), function (v) {
    var src = v.getAttribute("src");
    v.addEventListener("loadedmetadata", function () {
      ok.push(src + ":" + v.duration.toFixed(3) + ":" + v.videoWidth + "x" + v.videoHeight); put();
    });
    v.addEventListener("error", function () {
      bad.push(src + ":" + (v.error ? v.error.code : "?")); put();
    });
    if (v.readyState >= 1) { v.dispatchEvent(new Event("loadedmetadata")); }
  });
  put();
});
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; });
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.setAttribute("data-images-ok", ok.length + "/" + imgs.length);
  document.body.setAttribute("data-images-failed",
    bad.map(function (i) { return i.getAttribute("src"); }).join(" "));
});
"""

_STYLE = """
body { font-family: sans-serif; max-width: 1500px; margin: 1em auto; padding: 0 1em; color: #222; }
h1 { font-size: 1.4em; } h2 { font-size: 1.15em; margin-top: 1.8em; border-bottom: 1px solid #ccc; }
.caption { max-width: 60em; line-height: 1.4; }
.numbers { font-family: monospace; font-size: 0.9em; color: #444; }
.missing { color: #a00; }
img, video { max-width: 100%; height: auto; border: 1px solid #ddd; }
table { border-collapse: collapse; } td { padding: 0.1em 0.8em 0.1em 0; }
"""


def _numbers(name: str, data: dict) -> str:
    """One line of the JSON's headline numbers under a picture."""
    if name == "latent":
        return (f"{len(data['samples'])} states; mean MSE {data['mean_mse']:.4g}, "
                f"mean PSNR {data['mean_psnr']:.1f} dB ({data['error_space']})")
    if name == "imagine":
        steps = data["steps"]
        return (f"horizon {data['horizon']} from t={data['t0']}; MSE at step 1: "
                f"{steps[min(1, len(steps) - 1)]['mse']:.4g}, at step {data['horizon']}: "
                f"{steps[-1]['mse']:.4g}; spread at the end: {steps[-1]['spread']:.3g}")
    if name == "tree":
        return (f"{data['simulations']} simulations, {data['num_nodes']} nodes "
                f"({data['shown_nodes']} shown); red path {data['best_path']} with return "
                f"{data['best_return']:.4g}; action played a{data['chosen_action']}")
    if name == "play":
        eps = data["episodes"]
        rets = ", ".join(f"{e['return']:.1f}" for e in eps)
        lengths = ", ".join(str(e["length"]) for e in eps)
        return (f"{len(eps)} episode(s): returns {rets}; lengths {lengths}; {data['frames']} frames "
                f"{data['frame_width']}x{data['frame_height']}, {data['codec']}, checkpoint step "
                f"{data['checkpoint_step']}")
    if name == "curves":
        return "; ".join(f"{r['label']}: best max {max(r['return_max']):.4g} over "
                         f"{len(r['return_max'])} evaluations" for r in data["runs"])
    return ""


def write_report(run_dir: str | Path, title: str, notes: dict[str, str] | None = None) -> Path:
    """Gather the pictures in <run_dir>/explain/ into report.html; `notes` explain missing ones."""
    out = explain_dir(run_dir)
    notes = notes or {}
    parts = [f"<!doctype html>\n<html lang='en'><head><meta charset='utf-8'>"
             f"<title>{html.escape(title)}</title><style>{_STYLE}</style>"
             f"<script>{_CHECK_SCRIPT}</script></head><body>",
             f"<h1>{html.escape(title)}</h1>",
             f"<p class='caption'>Made {time.strftime('%Y-%m-%d %H:%M')} by "
             f"<code>lucidzero explain report</code>. Each picture is a file in this folder "
             f"(PNG; the tree and the curves also as SVG); the numbers behind each are in the JSON "
             f"beside it.</p>"]
    parts += _video_section(out, notes)
    for name, heading, png, js, caption in SECTIONS:
        parts.append(f"<h2 id='{name}'>{html.escape(heading)}</h2>")
        if (out / png).is_file():
            svg = out / png.replace(".png", ".svg")
            link = f" (<a href='{svg.name}'>SVG</a>)" if svg.is_file() else ""
            parts.append(f"<p class='caption'>{html.escape(caption)}{link}</p>")
            parts += _numbers_line(out, name, js)
            parts.append(f"<a href='{png}'><img src='{png}' alt='{html.escape(heading)}'></a>")
        else:
            why = notes.get(name, "not made yet: run `lucidzero explain " + name + "`")
            parts.append(f"<p class='missing'>{html.escape(why)}</p>")
    parts.append("</body></html>\n")
    path = out / "report.html"
    path.write_text("\n".join(parts))
    return path


def _numbers_line(out: Path, name: str, js: str) -> list[str]:
    """The figure's key numbers from its JSON beside it, as one paragraph linking the file;
    nothing when the JSON is missing or lacks them."""
    if not (out / js).is_file():
        return []
    try:
        line = _numbers(name, json.loads((out / js).read_text()))
    except (KeyError, ValueError, IndexError, TypeError):
        line = ""
    return [f"<p class='numbers'>{html.escape(line)} (<a href='{js}'>{js}</a>)</p>"] if line else []


def _video_section(out: Path, notes: dict[str, str]) -> list[str]:
    name, heading, mp4, js, caption = VIDEO
    parts = [f"<h2 id='{name}'>{html.escape(heading)}</h2>"]
    if not (out / mp4).is_file():
        why = notes.get(name, "not made yet: run `lucidzero play --run-dir D`")
        return parts + [f"<p class='missing'>{html.escape(why)}</p>"]
    parts.append(f"<p class='caption'>{html.escape(caption)}</p>")
    parts += _numbers_line(out, name, js)
    parts.append(f"<video src='{mp4}' controls loop muted preload='auto'></video>")
    return parts


def run_report(loaded: Loaded | None, run_dir: str | Path,
               makers: dict[str, Callable[[], list[Path]]] | None,
               notes: dict[str, str] | None = None) -> list[Path]:
    """Make each picture with `makers` (None: only gather what exists), then write the page.
    A picture that cannot be made (the muzero baseline has no decoder) gets a note instead;
    `notes` gives the reasons for pictures not attempted."""
    paths: list[Path] = []
    notes = dict(notes or {})
    for name, make in (makers or {}).items():
        try:
            paths += make()
        except ExplainError as e:
            notes[name] = str(e)
            note(str(e))
    title = f"LucidZero run {Path(run_dir).resolve().name}"
    if loaded is not None:
        title += f": {loaded.describe()}"
    paths.append(write_report(run_dir, title, notes))
    return paths
