"""Read-offs of a time-against-error ladder and its outputs: per (scene, variant) the
fitted time per spp, the equal-error time and equal-time error against the baseline,
``points.json``/``.csv``, ``summary.md`` and one log-log plot per scene.
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from pathlib import Path
from typing import Any

import numpy as np

from torchpt.io.atomic import atomic_path, write_text_atomic


# ---------------------------------------------------------------------------- read-offs
def fit_time(spp: list[int], times: list[float]) -> tuple[float, float]:
    """Least-squares ``time = a + b * spp`` with a, b >= 0 (fixed cost + per-sample cost)."""
    x, y = np.asarray(spp, np.float64), np.asarray(times, np.float64)
    if len(x) < 2 or np.ptp(x) == 0:
        return 0.0, float(y.mean() / max(x.mean(), 1.0))
    b, a = np.polyfit(x, y, 1)
    if a < 0:  # through the origin
        a, b = 0.0, float((x * y).sum() / (x * x).sum())
    if b < 0:
        a, b = float(y.mean()), 0.0
    return float(a), float(b)


#: A ladder point is a spike (left out of the time fit) when a point with more samples
#: took less than 1/SPIKE_FACTOR of its time.
SPIKE_FACTOR = 1.5


def time_spikes(times: list[float]) -> list[int]:
    """Indices of one variant's ladder points (sorted by spp) whose time is a spike.

    More samples never cost less, so a point that took over SPIKE_FACTOR × the time of
    a point with more samples measured something else: a recompile, another process.
    (One recompile can make a 2-spp point take 40× the 4-spp one; left in the
    least-squares fit, that point flattens the line to a constant.)
    """
    out, later_min = [], math.inf
    for i in range(len(times) - 1, -1, -1):
        if times[i] > SPIKE_FACTOR * later_min:
            out.append(i)
        later_min = min(later_min, times[i])
    return sorted(out)


def curve_points(points: list[dict[str, Any]], scene: str, variant: str, metric: str = "relmse", smooth: bool = True):
    """[(time, error, spp)] sorted by spp. ``smooth``: times from :func:`fit_time` over the
    points that are not :func:`time_spikes`, so that timing noise (a busy machine, a
    recompile) cannot make the curve run backwards in time or bend it."""
    pts = sorted((p for p in points if p["scene"] == scene and p["variant"] == variant), key=lambda p: p["spp"])
    times = [float(p["time_s"]) for p in pts]
    if smooth and len(pts) >= 2:
        drop = set(time_spikes(times))
        keep = [i for i in range(len(pts)) if i not in drop]
        a, b = fit_time([pts[i]["spp"] for i in keep], [times[i] for i in keep])
        times = [a + b * p["spp"] for p in pts]
    return [(t, float(p[metric]), int(p["spp"])) for t, p in zip(times, pts)]


def time_at_error(curve: list[tuple[float, float, int]], err: float) -> tuple[float, str]:
    """Time at which ``curve`` (sorted by spp) reaches ``err``, log-log interpolated.

    The flag is '' (interpolated), '<=' (already reached at the first point: an upper
    bound) or '~' (extrapolated past the last point with error ∝ 1/time, the Monte
    Carlo rate).
    """
    if not curve:
        return math.nan, "n/a"
    t0, e0, _ = curve[0]
    if e0 <= err:
        return t0, "<="
    for (ta, ea, _), (tb, eb, _) in zip(curve, curve[1:]):
        if eb <= err < ea and ea > 0 and eb > 0:
            f = (math.log(err) - math.log(ea)) / (math.log(eb) - math.log(ea))
            return math.exp(math.log(ta) + f * (math.log(tb) - math.log(ta))), ""
    tl, el, _ = curve[-1]
    return tl * el / err, "~"


def error_at_time(curve: list[tuple[float, float, int]], t: float) -> tuple[float, str]:
    """Error of ``curve`` at time ``t``, log-log interpolated; '~' = extrapolated with error ∝ 1/time."""
    if not curve:
        return math.nan, "n/a"
    by_t = sorted(curve)
    if t < by_t[0][0]:
        return by_t[0][1] * by_t[0][0] / t, "~"
    for (ta, ea, _), (tb, eb, _) in zip(by_t, by_t[1:]):
        if ta <= t <= tb and ta > 0 and ea > 0 and eb > 0:
            f = 0.0 if tb == ta else (math.log(t) - math.log(ta)) / (math.log(tb) - math.log(ta))
            return math.exp(math.log(ea) + f * (math.log(eb) - math.log(ea))), ""
    tl, el, _ = by_t[-1]
    return el * tl / t, "~" if t > tl else ""


def readoffs(points: list[dict[str, Any]], baseline: str, metric: str = "relmse",
             smooth: bool = True) -> list[dict[str, Any]]:
    """Per scene and variant: equal-time error ratio and equal-error speed-up against ``baseline``.

    The baseline's last ladder point (highest spp) sets the target time T and error E.
    With ``smooth`` the times are the fitted ``a + b * spp`` of each variant.
    """
    rows = []
    for scene in dict.fromkeys(p["scene"] for p in points):
        base = curve_points(points, scene, baseline, metric, smooth)
        if not base:
            continue
        t_b, e_b, spp_b = base[-1]
        for variant in dict.fromkeys(p["variant"] for p in points if p["scene"] == scene):
            cur = curve_points(points, scene, variant, metric, smooth)
            if variant == baseline:  # its own read-off is its last point (a noisy curve could say otherwise)
                (t_v, ft), (e_v, fe) = (t_b, ""), (e_b, "")
            else:
                t_v, ft = time_at_error(cur, e_b)
                e_v, fe = error_at_time(cur, t_b)
            rows.append({"scene": scene, "variant": variant, "baseline": baseline, "baseline_spp": spp_b,
                         "baseline_time_s": t_b, "baseline_error": e_b, "error_at_equal_time": e_v,
                         "error_flag": fe, "error_ratio": e_b / e_v if e_v > 0 else math.inf,
                         "time_at_equal_error_s": t_v, "time_flag": ft,
                         "speedup": t_b / t_v if t_v > 0 else math.inf,
                         "first_spp": cur[0][2], "first_time_s": cur[0][0],
                         "last_spp": cur[-1][2], "last_time_s": cur[-1][0], "last_error": cur[-1][1]})
    return rows


# ---------------------------------------------------------------------------- outputs
def _ms(s: float) -> str:
    return f"{s * 1e3:.1f} ms" if s < 10 else f"{s:.1f} s"


def _bound(time_flag: str) -> str:
    """Speed-up qualifier: a time that is an upper bound makes the speed-up a lower bound."""
    return {"<=": "≥", "~": "~"}.get(time_flag, "")


def _compared(ratio: float, better: str, worse: str, other: str) -> str:
    """``ratio`` (> 1 is better) as "2.10× <better> than <other>", "1.50× <worse> than
    <other>" or "as <good> as <other>"."""
    if ratio == math.inf:
        return f"immeasurably {better} than {other}"
    if not math.isfinite(ratio) or ratio <= 0:
        return f"not comparable with {other}"
    if abs(ratio - 1.0) < 0.005:
        return f"as {better.removesuffix('er')} as {other}"
    return f"{ratio:.2f}× {better} than {other}" if ratio > 1 else f"{1 / ratio:.2f}× {worse} than {other}"


def readoff_sentence(r: dict[str, Any]) -> str:
    """One read-off row of :func:`readoffs` as plain sentences: which variant is faster
    or slower than the baseline, by how much, at which error; and its error at the
    baseline's time."""
    v, b = f"**{r['variant']}**", r["baseline"]
    err, spp_b, t_b = f"{r['baseline_error']:.3e}", r["baseline_spp"], _ms(r["baseline_time_s"])
    t_v, speed = _ms(r["time_at_equal_error_s"]), r["speedup"]
    if r["time_flag"] == "<=":
        first = f"its first ladder point ({r['first_spp']} spp, {_ms(r['first_time_s'])})"
        if speed > 1:
            time_part = (f"{v} is at least {speed:.2f}× faster than {b} at {b}'s relMSE of {err} ({spp_b} spp, "
                         f"{t_b}): {first} is already below that error.")
        else:
            time_part = (f"{v} reaches {b}'s relMSE of {err} ({spp_b} spp, {t_b}) already at {first}, so it is "
                         f"at most {1 / speed:.2f}× slower than {b} at that error; whether it is faster this ladder "
                         f"cannot tell (start its ladder at fewer spp).")
    else:
        how = "" if r["time_flag"] == "" else (
            f" (extrapolated with relMSE ∝ 1/time: its last point, {r['last_spp']} spp, is above that error)")
        time_part = (f"{v} is {_compared(speed, 'faster', 'slower', b)} at {b}'s relMSE of {err}: "
                     f"{b} needs {t_b} ({spp_b} spp), "
                     f"{r['variant']} {t_v}{how}.")
    lower = _compared(r["error_ratio"], "lower", "higher", f"{b}'s")
    extra = " (extrapolated)" if r["error_flag"] == "~" else ""
    error_part = (f"At {b}'s time, {t_b}, its relMSE is {lower}: "
                  f"{r['error_at_equal_time']:.3e}{extra} against {err}.")
    return f"- {time_part} {error_part}"


def summary_markdown(result: dict[str, Any], baseline: str) -> str:
    pts = result["points"]
    rows = readoffs(pts, baseline)
    m = result["machine"]
    out = [f"# Benchmark `{result['config']}`: time against error", "",
           f"Machine: {m.get('gpu') or m['cpu']} ({m['device']}, {m['cpu_count']} CPU cores, torch "
           f"{m['torch']}, {m['torch_threads']} threads), {m['date']}.", "",
           "relMSE on linear HDR against the cached torchpt reference; PSNR/SSIM on clamp-tone-mapped sRGB. "
           f"Read-offs against `{baseline}` at its highest spp: *equal time* = the variant's relMSE at the "
           "baseline's time (× lower); *equal error* = the variant's time to the baseline's relMSE "
           "(× faster). Read-off times come from a least-squares fit time = a + b·spp per variant (fixed cost "
           "+ per-sample cost), so timing noise cannot reverse a curve; the table's time column is measured. "
           "`~` = extrapolated with relMSE ∝ 1/time, `<=` = reached already at the first ladder point.", ""]
    for scene in dict.fromkeys(p["scene"] for p in pts):
        ref = result["references"].get(scene, {})
        out += [f"## {scene}", "", f"Reference: {ref.get('spp')} spp {ref.get('integrator')} "
                f"(key `{str(ref.get('key', ''))[:16]}`).", "",
                "| variant | spp | time | relMSE | PSNR | SSIM | samples/s | relMSE at equal time | × lower "
                "| time to equal error | × faster |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        last = {}
        for p in pts:
            if p["scene"] == scene:
                last[p["variant"]] = p
        sentences = []
        for r in (r for r in rows if r["scene"] == scene):
            p = last[r["variant"]]
            ratios = (("baseline", "baseline") if r["variant"] == baseline else
                      (f"{r['error_ratio']:.2f}×", f"{_bound(r['time_flag'])}{r['speedup']:.2f}×"))
            out.append(f"| {r['variant']} | {p['spp']} | {_ms(p['time_s'])} | {p['relmse']:.3e} | {p['psnr']:.2f} "
                       f"| {p['ssim']:.4f} | {p['samples_per_s']:.3g} | {r['error_flag']}{r['error_at_equal_time']:.3e} "
                       f"| {ratios[0]} | {r['time_flag']}{_ms(r['time_at_equal_error_s'])} | {ratios[1]} |")
            if r["variant"] != baseline:
                sentences.append(readoff_sentence(r))
        out += [""] + sentences + [""]
        if (Path(result.get("out_dir", ".")) / f"{scene}.png").is_file():
            out += [f"![{scene}]({scene}.png)", ""]
    if result.get("skipped"):
        out += ["Skipped variants:", ""] + [f"- {k}: {v}" for k, v in result["skipped"].items()] + [""]
    return "\n".join(out)


def plot_scene(points: list[dict[str, Any]], scene: str, baseline: str, path: Path) -> bool:
    """Log-log relMSE vs time, one curve per variant, with the read-off lines; False without matplotlib."""
    try:
        import matplotlib  # noqa: PLC0415

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt  # noqa: PLC0415
    except Exception:  # noqa: BLE001
        return False
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=110)
    variants = list(dict.fromkeys(p["variant"] for p in points if p["scene"] == scene))
    for v in variants:
        c = curve_points(points, scene, v, smooth=False)
        fit = curve_points(points, scene, v)
        line = ax.loglog([x[0] for x in c], [x[1] for x in c], "o", label=v, ms=5 if v == baseline else 4)[0]
        ax.loglog([x[0] for x in fit], [x[1] for x in fit], "-", color=line.get_color(), lw=2 if v == baseline else 1.2,
                  alpha=0.7)
        for t, e, s in c:
            ax.annotate(str(s), (t, e), fontsize=6, xytext=(2, 2), textcoords="offset points")
    rows = [r for r in readoffs(points, baseline) if r["scene"] == scene]
    if rows:
        t_b, e_b = rows[0]["baseline_time_s"], rows[0]["baseline_error"]
        ax.axhline(e_b, color="gray", ls="--", lw=0.8, label=f"equal error ({baseline} @ {rows[0]['baseline_spp']} spp)")
        ax.axvline(t_b, color="gray", ls=":", lw=0.8, label="equal time")
        for r in rows:
            if r["variant"] != baseline:
                ax.plot([r["time_at_equal_error_s"]], [e_b], "kx", ms=6)
                ax.plot([t_b], [r["error_at_equal_time"]], "k+", ms=8)
    ax.set_xlabel("time per image (s, render + denoise; dots measured, lines fitted a + b·spp)")
    ax.set_ylabel("relMSE vs reference")
    ax.set_title(f"{scene}: error vs time")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp)
    plt.close(fig)
    return True


def write_outputs(result: dict[str, Any], out_dir: Path, baseline: str, plots: bool = True) -> list[Path]:
    """points.json, points.csv, <scene>.png (optional), summary.md."""
    out_dir.mkdir(parents=True, exist_ok=True)
    result["out_dir"] = str(out_dir)
    result["readoffs"] = readoffs(result["points"], baseline)
    written = []
    p = out_dir / "points.json"
    write_text_atomic(p, json.dumps(result, indent=2, default=str))
    written.append(p)
    p = out_dir / "points.csv"
    if result["points"]:
        table = io.StringIO(newline="")
        w = csv.DictWriter(table, fieldnames=list(result["points"][0]))
        w.writeheader()
        w.writerows(result["points"])
        with atomic_path(p) as tmp:
            tmp.write_bytes(table.getvalue().encode("utf-8"))
        written.append(p)
    if plots:
        for scene in dict.fromkeys(q["scene"] for q in result["points"]):
            png = out_dir / f"{scene}.png"
            if plot_scene(result["points"], scene, baseline, png):
                written.append(png)
            else:
                print("torchpt bench: plots skipped: matplotlib is not installed (pip install matplotlib, "
                      "or pass --no-plots)", file=sys.stderr)
                break
    p = out_dir / "summary.md"
    write_text_atomic(p, summary_markdown(result, baseline))
    written.append(p)
    return written
