"""Command line: `python -m legau_min [--debug] COMMAND [options]`; `python -m legau_min COMMAND --help` for each.

Each command lives in the module that owns it; this file only dispatches (imports are lazy, so
`--help` of one command does not pay for torch start-up of another). A user error (errors.UserError: a bad
option, a missing or damaged file) prints one line, `error: ...`, and exits with status 2; `--debug` before the
command shows its traceback instead. Programming errors keep their traceback.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS = {
    # name: ("module", "function", "one-line help")
    "demo": ("legau_min.demo", "main", "the README's main job: predict on a shipped sample and draw it"),
    "make-data": ("legau_min.data", "make_data_main", "generate a synthetic dataset on disk"),
    "bench-data": ("legau_min.data", "bench_data_main", "renderer views/s and sample generation samples/s"),
    "make-samples": ("legau_min.data", "make_samples_main", "regenerate data_samples/legau_samples (sample data)"),
    "make-text": ("legau_min.text", "make_text_main", "re-embed the category vocabulary (needs the [text] extra)"),
    "bench-splat": ("legau_min.splat_bench", "bench_main", "Gaussian splatter forward/backward timings and memory"),
    "bench-model": ("legau_min.model_bench", "main", "model parameters, step times, memory, per-component profile"),
    "train-encoder": ("legau_min.encoder_train", "train_main", "pretrain the frozen image encoder and its PCA"),
    "probe-encoder": ("legau_min.encoder_train", "probe_main", "linear probe: trained vs random frozen encoder"),
    "bench-shapes": ("legau_min.shapes", "bench_main", "make_object time and face counts per category"),
    "train": ("legau_min.train", "main", "train LEGAU (AdamW, cosine, checkpoints, validation, --resume)"),
    "bench-train": ("legau_min.train", "bench_main", "time a whole training step and its phases"),
    "ablate": ("legau_min.ablate", "main", "the ablation study: arms x seeds, trained, scored on test, bootstrapped"),
    "bench-refine": (
        "legau_min.model_bench",
        "bench_refine_main",
        "time per crop of test-time refinement (N = 0, 10, 30)",
    ),
    "tune-refine": (
        "legau_min.evaluate",
        "tune_refine_main",
        "choose test-time refinement on val and record it in the checkpoint (--refine auto)",
    ),
    "tune-pose": (
        "legau_min.evaluate",
        "tune_pose_main",
        "choose the pose estimator (--pose-from) on val and record it in the checkpoint (--pose-from auto)",
    ),
    "bench-pose": ("legau_min.model_bench", "bench_pose_main", "time per crop of each pose estimator (--pose-from)"),
    "bench-robust": (
        "legau_min.robust_bench",
        "main",
        "the model on frames with corrupted masks and depth, sensor filter on and off",
    ),
    "schedule-length": (
        "legau_min.schedule_study",
        "main",
        "the length study: runs of the shipped recipe at several lengths, summarised, the length chosen",
    ),
    "bench-field": (
        "legau_min.field_bench",
        "main",
        "the field's floors on the Gaussian grid (perfect fields) and the anchor term's diagnosis",
    ),
    "eval": ("legau_min.evaluate", "main", "pose and shape metrics of a checkpoint on held-out data"),
    "export-nocs": (
        "legau_min.nocs_format",
        "export_main",
        "write frames in the NOCS layout (color/depth/mask/coord/meta)",
    ),
    "predict": ("legau_min.predict", "main", "pose, size, NOCS and Gaussians for one RGB-D crop or a full frame"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    debug = bool(argv) and argv[0] == "--debug"
    if debug:
        argv = argv[1:]
    if not argv or argv[0] in ("-h", "--help", "help"):
        print("usage: python -m legau_min [--debug] COMMAND [options]\n\ncommands:")
        for name, (_, _, doc) in COMMANDS.items():
            print(f"  {name:<14} {doc}")
        print("\n--debug: show the traceback of a user error (otherwise one line, `error: ...`, exit status 2)")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in COMMANDS:
        print(f"error: unknown command {name!r}; known commands: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    from .errors import UserError

    module, func, _ = COMMANDS[name]
    try:
        result = getattr(importlib.import_module(module), func)(rest)
    except UserError as e:
        if debug:
            raise
        print(f"error: {e}", file=sys.stderr)
        return 2
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
