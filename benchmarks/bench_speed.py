"""Where a training step of the preset goes, and what each speed lever does to it, on this machine.

    .venv/bin/python benchmarks/bench_speed.py [--threads 1] [--steps 20] [--rounds 8] [--per-round 3] [--dataset DIR] \
        [--levers all|none|1,3,...] [--write docs/results/speed.md] [--key=value ...]

The step is ``training.train_step``'s: the batch indices, ``make_batch`` (frames indexed, to float
pixels, the augmentation), the forward pass and loss, the backward pass, gradient clipping, AdamW,
the loss terms read out and the weight average; on CA-full, the run's model, started as
``train.py`` starts it. The profile (torch.profiler, ``--steps`` steps after 3 untimed ones) steps
a copy of it with each phase in a span, checked to give train_step's losses. Within the forward and
backward passes each operator called from the step's code counts with everything under it (a
convolution's weight reorders, its batch norm's buffers); the convolutions also layer by layer,
both views' trunks together. The levers (benchmarks/speed_levers.py) are timed in turn, one fit
each from the same seed; the before/after table puts the kept levers together beside the preset.
Every time is printed with the machine's cores and vector units.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as train.py: idle threads must not spin

import argparse  # noqa: E402
import dataclasses  # noqa: E402
import datetime  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import _timing as timing  # noqa: E402
import torch  # noqa: E402
from bench_train import matmul_bound, training_flops  # noqa: E402
from torch.profiler import ProfilerActivity, profile, record_function  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # the previous step's augmentation, written out (tests/augment_reference.py)

import speed_levers as sl  # noqa: E402

from cap_torch.atomic import write_text_atomic  # noqa: E402
from cap_torch.config import load_config  # noqa: E402
from cap_torch.models import JobConfig, batches, training  # noqa: E402
from cap_torch.models.synthetic import synthetic_frames  # noqa: E402

#: Operator groups, by the first matching fragment of the name of the operator the step's code calls.
GROUPS = (("convolution", ("conv",)), ("batch norm", ("batch_norm", "batchnorm")),
          ("activation", ("relu", "gelu", "silu", "threshold")), ("pooling and means", ("pool", "mean")),
          ("matmul and linear", ("addmm", "mm", "linear", "matmul", "einsum")),
          ("reductions, logsumexp, softmax", ("logsumexp", "sum", "max", "softmax")))
PHASES = ("batch indices", "make_batch", "augmentation", "forward and loss", "backward", "gradient clipping",
          "optimizer (AdamW)", "loss terms to floats", "weight average")
LABELS = {"make_batch": "make_batch: frames indexed, to float pixels", "augmentation": "make_batch: augmentation"}


def spanned(fn, name: str):
    def inner(*args, **kwargs):
        with record_function(name):
            return fn(*args, **kwargs)
    return inner


def spanned_step(t, frames, model_cfg, fit_cfg) -> float:
    """``training.train_step`` and its ``update`` (one process), each phase in a span; the loss."""
    with record_function("step"):
        for group in t.optimizer.param_groups:
            group["lr"] = training.learning_rate(t.run.step, fit_cfg)
        with record_function(PHASES[0]):
            idx = frames.used[training.batch_indices(t.run.step, len(frames.used), fit_cfg.batch_size, fit_cfg.seed)]
        with record_function(PHASES[1]), sl.patched(batches, "augment", spanned(batches.augment, PHASES[2])):
            batch = training.make_batch(frames.data, idx, model_cfg, t.run.step, fit_cfg.seed, "cpu")
        t.stepped.train()
        with record_function(PHASES[3]):
            loss, info = t.stepped(batch, value_weight=frames.value_weight)
        if not torch.isfinite(loss):
            raise SystemExit(f"the loss is {float(loss)}")
        t.optimizer.zero_grad(set_to_none=True)
        with record_function(PHASES[4]):
            loss.backward()
        with record_function(PHASES[5]):
            if fit_cfg.grad_clip > 0:
                info["grad_norm"] = torch.nn.utils.clip_grad_norm_(t.stepped.parameters(), fit_cfg.grad_clip)
        with record_function(PHASES[6]):
            t.optimizer.step()
        with record_function(PHASES[7]):
            terms = {k: v.tolist() if k == "nll" else float(v) for k, v in info.items()}
        with record_function(PHASES[8]):
            t.ema.update_parameters(t.model)
        t.run.step += 1
    return terms["loss"]


def group_of(name: str) -> str:
    low = name.lower()
    return next((group for group, keys in GROUPS if any(k in low for k in keys)), "other operators")


def conv_layers(model_cfg, fit_cfg, frames) -> dict[tuple, dict]:
    """(input shape, weight shape, stride) -> the convolution's output shape, its count (one per
    view's trunk) and whether its input needs a gradient, from one forward pass with hooks."""
    t = sl.new_training(model_cfg, fit_cfg)
    layers: dict[tuple, dict] = {}

    def hook(module, inputs, output):
        key = (tuple(inputs[0].shape), tuple(module.weight.shape), module.stride[0])
        seen = layers.setdefault(key, {"out": tuple(output.shape), "n": 0, "grad_in": inputs[0].requires_grad})
        seen["n"] += 1

    handles = [m.register_forward_hook(hook) for m in t.model.modules() if isinstance(m, torch.nn.Conv2d)]
    idx = frames.used[: fit_cfg.batch_size]
    t.model(training.make_batch(frames.data, idx, model_cfg, 0, fit_cfg.seed, "cpu"), value_weight=frames.value_weight)
    for h in handles:
        h.remove()
    return layers


def phase_of(ev) -> tuple[str | None, object]:
    """The phase span an event is in and the operator under that span it belongs to."""
    top, p = ev, ev.cpu_parent
    while p is not None and p.name not in PHASES:
        top, p = p, p.cpu_parent
    return (p.name if p is not None else None), top


def find(ev, name: str):
    """The first event called ``name`` under ``ev`` (depth first), or None."""
    for child in ev.cpu_children:
        if child.name == name:
            return child
        if (found := find(child, name)) is not None:
            return found
    return None


def conv_key(ev, backward: bool) -> tuple | None:
    """(input shape, weight shape, stride) of an ``aten::conv2d`` or ``aten::convolution_backward`` event."""
    if ev is None:
        return None
    shapes, args = (ev.input_shapes[1:3], ev.concrete_inputs[4]) if backward else (ev.input_shapes[:2], ev.concrete_inputs[3])
    return tuple(shapes[0]), tuple(shapes[1]), args[0] if args else None


def attribute(events, layers: dict, steps: int) -> dict:
    """Per phase its seconds; per (group, pass) and per (layer, pass) the operators' seconds."""
    out = {"phases": dict.fromkeys(PHASES, 0.0), "groups": {}, "convs": {}, "other": {}, "aug": {}, "step": 0.0}
    for ev in events:
        s = ev.cpu_time_total / 1e6 / steps
        if ev.name in PHASES:
            out["phases"][ev.name] += s
        elif ev.name == "step":
            out["step"] += s
        phase, top = phase_of(ev)
        if top is ev and phase == PHASES[2]:
            out["aug"][ev.name] = out["aug"].get(ev.name, 0.0) + s
        if top is not ev or phase not in (PHASES[3], PHASES[4]):
            continue  # only the operators the forward and backward code calls, each with all under it
        group = group_of(ev.name)
        out["groups"][group, phase] = out["groups"].get((group, phase), 0.0) + s
        if group == "other operators":
            out["other"][ev.name] = out["other"].get(ev.name, 0.0) + s
        key = conv_key(ev if phase == PHASES[3] else find(ev, "aten::convolution_backward"), phase == PHASES[4]) if group == "convolution" else None
        if key in layers:
            out["convs"][key, phase] = out["convs"].get((key, phase), 0.0) + s
    out["phases"][PHASES[1]] -= out["phases"][PHASES[2]]  # make_batch's span holds the augmentation's
    return out


def profile_steps(model_cfg, fit_cfg, frames, steps: int) -> dict:
    """The attributed profile of ``steps`` spanned steps (after 3 untimed ones), the median
    ``train_step`` without the profiler over as many, and the largest loss difference of the
    spanned steps from train_step's (the profiled step is train_step's)."""
    ref, t = sl.new_training(model_cfg, fit_cfg), sl.new_training(model_cfg, fit_cfg)
    gap = max(abs(training.train_step(ref, frames, model_cfg, fit_cfg, "cpu")["loss"] - spanned_step(t, frames, model_cfg, fit_cfg))
              for _ in range(3))
    times = []
    for _ in range(steps):
        t0 = time.perf_counter()
        training.train_step(ref, frames, model_cfg, fit_cfg, "cpu")
        times.append(time.perf_counter() - t0)
    with profile(activities=[ProfilerActivity.CPU], record_shapes=True) as prof:
        for _ in range(steps):
            spanned_step(t, frames, model_cfg, fit_cfg)
    layers = conv_layers(model_cfg, fit_cfg, frames)
    return {**attribute(prof.events(), layers, steps), "median": statistics.median(times), "gap": gap, "layers": layers}




def native_bf16() -> bool:
    flags = timing.cpu_flags()
    return "avx512_bf16" in flags or "amx_bf16" in flags


def machine() -> str:
    return f"{timing.machine()} (torch kernels: {torch.backends.cpu.get_cpu_capability()})"


def profile_lines(prof: dict, flops: float, bound: float, where: dict) -> list[str]:
    """The step's figures, its phases, its operator groups and its convolutions, as Markdown."""
    step_s, batch = prof["median"], where["batch"]
    lines = [f"Step: {1e3 * step_s:.1f} ms median over {where['steps']} `train_step`s without the profiler ({batch / step_s:.0f} frames/s), "
             f"{flops / 1e9:.2f} GFLOP (forward and backward, `torch.utils.flop_counter`), {flops / step_s / 1e9:.1f} GFLOP/s = "
             f"{100 * flops / step_s / bound:.0f}% of the float32 matmul bound on the same threads ({bound / 1e9:.1f} GFLOP/s, "
             f"a 1024x1024 `torch.mm`); {where['machine']}.", "",
             f"Profiled (torch.profiler, {where['steps']} steps, its own overhead included): {1e3 * prof['step']:.1f} ms a step. The profiled "
             f"copy of the step gives `train_step`'s losses (largest difference over 3 steps: {prof['gap']:.1g}).", "",
             "| phase | ms per step | share |", "|---|---|---|"]
    spans = sum(prof["phases"].values())
    rows = [(LABELS.get(p, p), s) for p, s in prof["phases"].items()] + [("the rest (learning rate, finiteness check, zero_grad)", prof["step"] - spans)]
    lines += [f"| {p} | {1e3 * s:.2f} | {100 * s / prof['step']:.1f}% |" for p, s in rows]
    lines += ["", f"Forward and backward by operator: each operator the step's code calls, with all it calls ({where['machine']}):", "",
              "| operators | forward and loss, ms | backward, ms | share of the two passes |", "|---|---|---|---|"]
    both = prof["phases"][PHASES[3]] + prof["phases"][PHASES[4]]
    groups = {g for g, _ in prof["groups"]}
    fwd = {g: prof["groups"].get((g, PHASES[3]), 0.0) for g in groups}
    bwd = {g: prof["groups"].get((g, PHASES[4]), 0.0) for g in groups}
    for g in sorted(groups, key=lambda g: -(fwd[g] + bwd[g])):
        lines.append(f"| {g} | {1e3 * fwd[g]:.2f} | {1e3 * bwd[g]:.2f} | {100 * (fwd[g] + bwd[g]) / both:.1f}% |")
    py_f, py_b = prof["phases"][PHASES[3]] - sum(fwd.values()), prof["phases"][PHASES[4]] - sum(bwd.values())
    lines.append(f"| Python between the operators | {1e3 * py_f:.2f} | {1e3 * py_b:.2f} | {100 * (py_f + py_b) / both:.1f}% |")
    top = sorted(prof["other"].items(), key=lambda kv: -kv[1])[:6]
    aug = sorted(prof["aug"].items(), key=lambda kv: -kv[1])[:8]
    lines += ["", "The largest of the other operators: " + ", ".join(f"`{k}` {1e3 * v:.2f} ms" for k, v in top) + ". The augmentation's "
              "operators: " + ", ".join(f"`{k}` {1e3 * v:.2f} ms" for k, v in aug) + "."]
    return lines + [""] + conv_lines(prof, batch, where["machine"])


def conv_lines(prof: dict, batch: int, where: str) -> list[str]:
    lines = [f"The convolutions layer by layer, both views' trunks together (3x3, each followed by batch norm and ReLU; {where}):", "",
             "| convolution | trunks | forward ms | backward ms | GFLOP a step, forward + backward | forward GFLOP/s | backward GFLOP/s |",
             "|---|---|---|---|---|---|---|"]
    for key, layer in prof["layers"].items():
        (_, c_in, h, w), (c_out, _, kh, kw), stride = key
        fwd_flops = layer["n"] * 2 * layer["out"][0] * c_out * layer["out"][2] * layer["out"][3] * c_in * kh * kw
        bwd_flops = fwd_flops * (2 if layer["grad_in"] else 1)  # the input's gradient and the weight's (no input gradient for pixels)
        f, b = prof["convs"].get((key, PHASES[3]), 0.0), prof["convs"].get((key, PHASES[4]), 0.0)
        lines.append(f"| {c_in} -> {c_out} channels, {h}x{w} in, stride {stride} | {layer['n']} | {1e3 * f:.2f} | {1e3 * b:.2f} | "
                     f"{(fwd_flops + bwd_flops) / 1e9:.3f} | {fwd_flops / max(f, 1e-9) / 1e9:.1f} | {bwd_flops / max(b, 1e-9) / 1e9:.1f} |")
    return lines


def lever_lines(runs: list, flops: float, where: dict) -> list[str]:
    base = runs[0]
    kept = {id(r) for r in sl.kept(runs)}
    lines = [f"Each lever on a fit of its own from the same seed, the same batches; {where['rounds']} turns of {where['per_round']} steps each, "
             f"in turn (A B C ... A B C ...) in one process after {sl.WARMUP} untimed steps; median step; {where['machine']} "
             f"unless the row says. Kept: {sl.KEEP_RATIO:.2f}x or more per core used, the loss within "
             f"{sl.LOSS_TOLERANCE:g} of the preset's over the first {sl.WARMUP} steps.", "",
             f"| lever | ms per step | vs the preset | GFLOP/s | largest loss difference, first {sl.WARMUP} steps | first step, s | slowest timed step, s "
             "| kept |", "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        if r.error:
            lines.append(f"| {r.lever.name} | fails here: {r.error.replace('|', '/')} | - | - | - | - | - | no |")
            continue
        ratio = base.median / r.median
        vs = "1 (itself)" if r is base else f"{ratio:.2f}x" + (f" on {r.lever.cores} x the cores: {ratio / r.lever.cores:.2f}x per core"
                                                               if r.lever.cores > 1 else "")
        gap = "-" if r is base else f"{sl.loss_gap(r, base):.1g}"
        note = f" ({r.lever.note})" if r.lever.note else ""
        lines.append(f"| {r.lever.name}{note} | {1e3 * r.median:.1f} | {vs} | {flops / r.median / 1e9:.1f} | {gap} | {r.first_s:.1f} | {max(r.times):.2f} | "
                     f"{'-' if r is base else 'yes' if id(r) in kept else 'no'} |")
    lines += ["", "The batch per thread across processes (not rerun here: two `torchrun` launches a turn): two processes of one thread, "
              "32 frames each, trained one fit at 0.63x the rate of one process of two threads on the whole batch (247 against 394 frames/s; "
              "`benchmarks/bench_train.py --processes 1 2` in `benchmarks/bench_scale.py`, [scale.md](scale.md), on another machine: "
              "2 cores, Intel Xeon @ 2.00GHz, AVX-512)."]
    return lines


def before_after_lines(before, after, flops: float, fit_steps: int, where: dict) -> list[str]:
    if after is None:
        return [f"No lever is kept ({sl.KEEP_RATIO:.2f}x per core with the same numbers): after = before, the preset as it is."]
    lines = [f"Before: {before.lever.name}; after: {after.lever.name}. Timed side by side as the levers are ({where['machine']}).", "",
             "| | before | after | after / before |", "|---|---|---|---|"]
    rows = [("ms per step", 1e3 * before.median, 1e3 * after.median), ("frames/s", where["batch"] / before.median, where["batch"] / after.median),
            ("GFLOP/s", flops / before.median / 1e9, flops / after.median / 1e9), ("first step, s", before.first_s, after.first_s),
            (f"a fit's {fit_steps} steps and the first, min", (fit_steps * before.median + before.first_s) / 60,
             (fit_steps * after.median + after.first_s) / 60)]
    lines += [f"| {name} | {a:.1f} | {b:.1f} | {b / a:.2f} |" for name, a, b in rows]
    return lines + [f"| largest loss difference, first {sl.WARMUP} steps | - | {sl.loss_gap(after, before):.1g} | - |"]


def load(args, cfg):
    """The frames (the labelled frames of ``--dataset``, or synthetic ones shaped as the preset's:
    64x64 front and bumper views side by side), the model's settings for them (CA-full) and the
    training data ``train_step`` draws from."""
    if args.dataset is not None:
        from cap_torch.data import load_frames

        frames = load_frames(args.dataset)
        frames = frames.subset(frames.labelled)
    else:
        frames = synthetic_frames(7, 6, image_size=64, seed=0)
        frames.images = torch.cat([torch.as_tensor(frames.images)] * 2, dim=2).numpy()  # two views, as the preset's rig
    model_cfg = training.resolve_input(dataclasses.replace(cfg.model, learner="ca_full"), frames.images)
    fit_cfg = dataclasses.replace(cfg.fit, num_threads=args.threads, device="cpu")
    data = training.training_data(frames, None, model_cfg, fit_cfg, "cpu", sl.World())
    return frames, model_cfg, fit_cfg, data


def chosen_levers(args, model_cfg, fit_cfg, data) -> list:
    note = "" if native_bf16() else "this CPU has no AVX-512 BF16 and no AMX: bfloat16 runs converted to and from float32, measured as not applicable"
    every = sl.levers(args.threads, fit_cfg.batch_size, note)
    if args.levers == "none":
        return []
    chosen = every if args.levers == "all" else [every[0]] + [every[int(i)] for i in args.levers.split(",") if int(i) > 0]
    for lever in chosen:
        if "uint8" in lever.name:
            lever.note = f"pixels within {sl.check_uint8(data, model_cfg, fit_cfg):g} of make_batch's over the first {sl.WARMUP} batches"
    return chosen


def measure(args, model_cfg, fit_cfg, data, say) -> tuple[list, object, object]:
    """The levers timed in turn, and the before/after pair: the preset and the kept levers
    together (timed again side by side when more than one is kept)."""
    chosen = chosen_levers(args, model_cfg, fit_cfg, data)
    if not chosen:
        return [], None, None
    runs = sl.time_levers(chosen, model_cfg, fit_cfg, data, args.rounds, args.per_round, say)
    kept = sl.kept(runs)
    previous = next((r for r in runs if r.lever.previous and not r.error), None)
    if not kept and previous is not None:  # before: the previous step; after: the preset's
        return runs, previous, runs[0]
    if len(kept) <= 1:
        return runs, runs[0], (kept[0] if kept else None)
    before, after = sl.time_levers([chosen[0], sl.combined(kept)], model_cfg, fit_cfg, data, args.rounds, args.per_round, say)
    return runs, before, (None if after.error else after)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", type=Path, default=None, help="the labelled frames of this recording (default: synthetic frames of the preset's shape)")
    ap.add_argument("--config", default="default")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the preset's fit.num_threads is 1)")
    ap.add_argument("--steps", type=int, default=20, help="profiled steps")
    ap.add_argument("--rounds", type=int, default=8, help="turns of the levers")
    ap.add_argument("--per-round", type=int, default=3, help="steps of a lever a turn")
    ap.add_argument("--levers", default="all", help="all, none, or the lever rows to time beside the preset (1,3,...)")
    ap.add_argument("--write", type=Path, default=None, help="write the page to this Markdown file")
    args, overrides = ap.parse_known_args()
    if min(args.steps, args.threads, args.rounds, args.per_round) < 1:
        raise SystemExit("error: --steps, --threads, --rounds and --per-round must be at least 1")
    torch.set_num_threads(args.threads)
    load_before, t0 = os.getloadavg(), time.perf_counter()
    cfg = load_config(JobConfig, "train", args.config, overrides)
    frames, model_cfg, fit_cfg, data = load(args, cfg)
    say = lambda line: print(line, file=sys.stderr, flush=True)  # noqa: E731
    where = {"machine": f"{machine()}, {args.threads} thread(s)", "batch": fit_cfg.batch_size, "steps": args.steps, "threads": args.threads,
             "rounds": args.rounds, "per_round": args.per_round}
    say(f"profiling {args.steps} steps on {where['machine']}")
    prof = profile_steps(model_cfg, fit_cfg, data, args.steps)
    flops, bound = training_flops(model_cfg, fit_cfg), matmul_bound(args.threads)
    torch.set_num_threads(args.threads)
    say("timing the levers")
    runs, before, after = measure(args, model_cfg, fit_cfg, data, say)
    sl.cleanup()
    text = page(args, frames, model_cfg, fit_cfg, prof, runs, before, after, flops, bound, where, (load_before, os.getloadavg(), time.perf_counter() - t0))
    print(text)
    if args.write:
        write_text_atomic(args.write, text)


def page(args, frames, model_cfg, fit_cfg, prof, runs, before, after, flops, bound, where, when) -> str:
    cmd = " ".join([f"nice -n {os.nice(0)} .venv/bin/python benchmarks/bench_speed.py", *sys.argv[1:]])
    (l1, l5, _), (a1, _, _), wall = when
    lines = ["# Where a training step goes, and what each speed lever does", "",
             f"Written by `{cmd}` in one run of {wall / 60:.1f} min on {datetime.date.today()}: {machine()}; torch {torch.__version__}; "
             f"load average {l1:.2f} (5 min: {l5:.2f}) before, {a1:.2f} after. Frames {tuple(model_cfg.input_size)} (front and bumper views "
             f"side by side), {len(frames):,} labelled frames of {args.dataset or 'synthetic frames'}; CA-full, batch {fit_cfg.batch_size}, "
             f"preset `{args.config}`. {args.threads} torch thread(s)"
             + (": the preset's `fit.num_threads` (each of `jobs = 3` fits steps on one thread, the three at once on the cores), so this "
                "is the step a fit runs; two threads on one batch are a lever row." if args.threads == 1 else "."), "",
             "## The step", "", *profile_lines(prof, flops, bound, where)]
    if runs:
        lines += ["", "## The levers", "", *lever_lines(runs, flops, where), "", "## Before and after", "",
                  *before_after_lines(before, after, flops, fit_cfg.steps, where)]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
