"""``dinoreg-edge adapt``: a bundle fine-tuned on the user's own recording, with no ground truth.

:meth:`SiteAdapter.run` is the list of named steps (docs/design.md, "Adapting to a site"):

1. ``estimate_poses``  the stream tracker + loop closures + a pose graph (:mod:`adapt.site_poses`),
                      or the recording's own poses with ``use_poses``; the trajectory (TUM) and,
                      where the recording has poses, its ATE against them;
2. ``build_pairs``     training pairs from the first frames, self-check pairs from the held-back
                      tail (:mod:`adapt.site_pairs`), a replay sample of the base's training data;
3. ``fine_tune``       the base checkpoint on them (:mod:`adapt.fine_tune`), then its release;
4. ``make_bundle``     export, quantize like the base (:mod:`adapt.site_bundle`), the acceptance
                      recalibrated on the site (:mod:`adapt.recalibrate`);
5. ``check``           base and adapted bundle on the tail (:mod:`adapt.self_check`);
6. ``record``          the ``adaptation`` field of the bundle's manifest: provenance and the check.

Every step leaves its result in the output folder; with ``resume`` a step whose result is there is
not run again (the fine-tuning continues its ``last.pt``).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dinoreg_edge.adapt.fine_tune import FineTuneSettings, fine_tune, replay_sample
from dinoreg_edge.adapt.recalibrate import recalibrate_acceptance
from dinoreg_edge.adapt.self_check import self_check
from dinoreg_edge.adapt.site_bundle import (
    base_checkpoint,
    export_adapted,
    quantize_like_base,
    recording_sha256,
    write_adaptation,
)
from dinoreg_edge.adapt.site_pairs import SitePairSettings, check_pairs, recording_scene, split_in_time, training_pairs
from dinoreg_edge.adapt.site_poses import SitePoses, SitePoseSettings, estimate_site_poses, tum_lines
from dinoreg_edge.core.memory import peak_rss_mb
from dinoreg_edge.data.pairs import load_pairs, write_pairs
from dinoreg_edge.errors import InputError
from dinoreg_edge.runtime.bundle import sha256_file, verify_bundle
from dinoreg_edge.version import __version__

RECALIBRATION_PAIRS = 24


@dataclass(frozen=True)
class AdaptSettings:
    """Everything ``adapt`` is told (the command's options)."""

    frames: tuple[int, int] | None = None
    use_poses: bool = False
    checkpoint: Path | None = None
    replay: tuple[Path, ...] = ()
    replay_root: Path | None = None
    threads: int = 2
    resume: bool = False
    poses: SitePoseSettings = field(default_factory=SitePoseSettings)
    pairs: SitePairSettings = field(default_factory=SitePairSettings)
    training: FineTuneSettings = field(default_factory=FineTuneSettings)


class SiteAdapter:
    """One adaptation: ``recording`` and the ``base`` bundle in, the adapted bundle in ``out/bundle``."""

    def __init__(
        self,
        recording: Path,
        base: Path,
        out: Path,
        settings: AdaptSettings,
        say: Callable[[str], None] = print,
        progress: Callable[[str, int, int], None] | None = None,
    ) -> None:
        self.recording, self.base, self.out, self.settings = Path(recording), Path(base), Path(out), settings
        self.say, self.progress = say, progress or (lambda _label, _done, _total: None)
        self.base_manifest = verify_bundle(self.base)
        self.checkpoint = base_checkpoint(self.base, self.base_manifest, settings.checkpoint)
        self.scene = recording_scene(self.recording)
        self.state: dict[str, Any] = {}
        self._prepare_folder()

    def run(self) -> dict[str, Any]:
        """The steps (the module docstring); returns the report that is also in ``out/adapt.json``."""
        for step in (self.estimate_poses, self.build_pairs, self.fine_tune, self.make_bundle, self.check, self.record):
            t0 = time.monotonic()
            if step() is not False:  # a step whose result was there (resume) returns False and keeps its time
                self.state.setdefault("seconds", {})[step.__name__] = round(time.monotonic() - t0, 1)
            self.state["peak_rss_mb"] = round(peak_rss_mb())  # of this process (a resumed run: since it resumed)
            # the peak after each step: the step that raised it is where the memory went (docs/adapt.md)
            self.state.setdefault("peak_rss_mb_after", {})[step.__name__] = self.state["peak_rss_mb"]
            self._save_state()
        return self.state

    # ------------------------------------------------------------------ the steps
    def estimate_poses(self) -> bool | None:
        """Step 1: the recording's poses (``poses.json``, ``trajectory.txt``)."""
        if self._done("poses"):
            return False
        if self.settings.use_poses:
            poses = {
                f.index: f.pose for f in self.scene.frames if np.isfinite(f.pose).all() and self._in_range(f.index)
            }
            if len(poses) < 3:
                raise InputError(f"--use-poses: {self.recording} has {len(poses)} frames with a pose in range")
            self.state["poses"] = {"source": "the recording's own poses (--use-poses)", "frames": len(poses)}
            self._write_poses(poses, None)
            return
        self.say(f"estimating the recording's poses: tracking {self.recording}, closing loops, a pose graph")
        found = self._estimate_site_poses()
        summary = found.summary()
        self.state["poses"] = {"source": "tracking + loop closures + pose graph (adapt.site_poses)", **summary}
        self._write_poses(dict(zip(found.keys.tolist(), found.poses)), found)
        errors = summary.get("errors")
        if errors:
            self.say(
                f"poses: ATE {100 * errors['tracked']['ate_rmse_m']:.2f} cm tracked -> "
                f"{100 * errors['optimised']['ate_rmse_m']:.2f} cm optimised (against the recording's own poses)"
            )

    def build_pairs(self) -> bool | None:
        """Step 2: ``pairs/train.json``, ``pairs/check.json`` and ``pairs/replay.json`` (on resume, only
        the check's pairs again when it is asked for another number of them)."""
        if self._done("pairs"):
            return self._check_pairs_again()
        poses = self._read_poses()
        train_keys, tail_keys = split_in_time(np.array(sorted(poses)), self.settings.pairs.holdout)
        folder = self.out / "pairs"
        train = training_pairs(self.scene, poses, train_keys)
        check = check_pairs(self.scene, poses, tail_keys, self.settings.pairs)
        write_pairs(train, folder / "train.json")
        write_pairs(check, folder / "check.json")
        replay = replay_sample(
            list(self.settings.replay),
            self.settings.training.replay_pairs,
            self.settings.training.seed,
            folder / "replay.json",
            self.settings.replay_root,
        )
        self.state["pairs"] = {
            "train_frames": [int(train_keys[0]), int(train_keys[-1])],
            "tail_frames": [int(tail_keys[0]), int(tail_keys[-1])],
            "train": train["counts"],
            "check": check["counts"],
            "replay": None if replay is None else len(load_pairs(replay).pairs),
            "settings": asdict(self.settings.pairs),
        }
        self.say(f"pairs: {train['counts']['total']} for training, {len(check['pairs'])} held back for the self-check")

    def _check_pairs_again(self) -> bool:
        """On resume: ``pairs/check.json`` drawn again (and the self-check run again) when the check's
        settings changed; the held-back share cannot change, the training pairs depend on it."""
        now = asdict(self.settings.pairs)
        # adaptations that predate the stored settings drew their check with these; their held-back
        # share is not recorded, so the one asked for now is taken on trust
        done = self.state["pairs"].get("settings", {"holdout": now["holdout"], "check_every": 2, "check_per_bin": 20})
        if done == now:
            return False
        if done["holdout"] != now["holdout"]:
            raise InputError(
                f"--holdout {now['holdout']}: this adaptation held back {done['holdout']} of the frames and "
                "trained on the rest; resume it with that share, or adapt again into a new --out"
            )
        poses = self._read_poses()
        _, tail_keys = split_in_time(np.array(sorted(poses)), now["holdout"])
        check = check_pairs(self.scene, poses, tail_keys, self.settings.pairs)
        write_pairs(check, self.out / "pairs" / "check.json")
        self.state["pairs"].update(check=check["counts"], settings=now)
        self.state.pop("self_check", None)
        self.say(f"pairs: {len(check['pairs'])} held back for the self-check (drawn again: its settings changed)")
        return True

    def fine_tune(self) -> bool | None:
        """Step 3: the fine-tuning in ``run/`` and its release ``checkpoint.pt`` (again when more steps are asked)."""
        done = self.state.get("training")
        if done and done["steps"] >= self.settings.training.steps:
            return False
        self.state.pop("bundle", None)
        from dinoreg_edge.model.release import write_release

        replay = self.out / "pairs" / "replay.json"
        report = fine_tune(
            self.checkpoint,
            self.out / "pairs" / "train.json",
            replay if replay.is_file() else None,
            self.out / "run",
            self.settings.training,
            progress=lambda done, total: self.progress("fine-tuning", done, total),
            say=self.say,
        )
        write_release(
            self.out / "run" / "last.pt", self.out / "checkpoint.pt", extra={"adapted_from": str(self.checkpoint)}
        )
        self.state["training"] = report

    def make_bundle(self) -> bool | None:
        """Step 4: ``bundle/`` (and ``bundle-fp32/`` when the base is quantized), acceptance recalibrated;
        made again on resume when the base's manifest changed since (e.g. it was given a verifier)."""
        base_sha = sha256_file(self.base / "manifest.json")
        if self._done("bundle"):
            if self.state["bundle"].get("base_manifest_sha256") == base_sha:
                return False
            self.say("the base bundle's manifest changed since the adapted bundle was made: making it again")
        quantized = bool(self.base_manifest.quantization)
        fp32 = self.out / ("bundle-fp32" if quantized else "bundle")
        pairs = self.out / "pairs" / "train.json"
        self.say(f"exporting the adapted model into {fp32}")
        export_adapted(self.out / "checkpoint.pt", self.base_manifest, pairs, fp32, say=self.say)
        bundle = quantize_like_base(
            self.base_manifest, fp32, self.out / "bundle", pairs, self.settings.threads, self.say
        )
        chosen = _spread(load_pairs(pairs).pairs, RECALIBRATION_PAIRS)
        report = recalibrate_acceptance(bundle, self.base_manifest.acceptance, chosen, self.settings.threads, self.say)
        self.state["bundle"] = {
            "path": str(bundle),
            "quantized": quantized,
            "acceptance_recalibration": report,
            "base_manifest_sha256": base_sha,
        }

    def check(self) -> bool | None:
        """Step 5: base and adapted bundle on the held-back tail."""
        if self._done("self_check"):
            return False
        pairs = load_pairs(self.out / "pairs" / "check.json").pairs
        self.say(f"self-check: the base and the adapted bundle on {len(pairs)} held-back pairs")
        source = "the recording's own poses" if self.settings.use_poses else "the estimated poses (pose graph)"
        self.state["self_check"] = self_check(
            self.base, self.out / "bundle", pairs, self.settings.threads, self.progress, source
        )

    def record(self) -> None:
        """Step 6: provenance and the self-check in the bundle's manifest (``adaptation``)."""
        keys = sorted(self._read_poses())
        write_adaptation(
            self.out / "bundle",
            {
                "adapter": f"dinoreg-edge {__version__}",
                "recording": str(self.recording.resolve()),
                "recording_frames": [keys[0], keys[-1], len(keys)],
                "recording_sha256": recording_sha256(self.scene, keys),
                "pose_source": self.state["poses"]["source"],
                "pose_errors": self.state["poses"].get("errors"),
                "steps": self.state["training"]["steps"],
                "training": {k: v for k, v in self.state["training"].items() if k != "skipped"},
                "settings": _jsonable(asdict(self.settings)),
                "base_bundle": str(self.base.resolve()),
                "base_manifest_sha256": sha256_file(self.base / "manifest.json"),
                "base_checkpoint_sha256": sha256_file(self.checkpoint),
                "self_check": self.state["self_check"],
                "verdict": "better" if self.state["self_check"]["better"] else "not better",
            },
        )

    # ------------------------------------------------------------------ helpers
    def _estimate_site_poses(self) -> SitePoses:
        from dinoreg_edge.app.deploy_config import KeyframeConfig
        from dinoreg_edge.devices.replay import open_source
        from dinoreg_edge.runtime.pipeline import Registrar
        from dinoreg_edge.runtime.stream import KeyframePolicy

        registrar = Registrar(self.base, threads=self.settings.threads)
        total = sum(self._in_range(f.index) for f in self.scene.frames)
        self.progress("tracking", 0, total)
        with open_source(self.recording) as source:
            frames = (f for f in source if self._in_range(f.index))
            return estimate_site_poses(
                frames,
                registrar,
                KeyframePolicy.from_config(KeyframeConfig()),
                self.settings.poses,
                progress=lambda n: self.progress("tracking", n, total),
            )

    def _in_range(self, index: int) -> bool:
        r = self.settings.frames
        return r is None or r[0] <= index < r[1]

    def _write_poses(self, poses: dict[int, np.ndarray], found: SitePoses | None) -> None:
        doc = {"frames": [int(k) for k in poses], "poses": [np.round(T, 9).tolist() for T in poses.values()]}
        (self.out / "poses.json").write_text(json.dumps(doc) + "\n")
        if found is not None:
            (self.out / "trajectory.txt").write_text("".join(tum_lines(found)))

    def _read_poses(self) -> dict[int, np.ndarray]:
        doc = json.loads((self.out / "poses.json").read_text())
        return {int(k): np.asarray(T, np.float64) for k, T in zip(doc["frames"], doc["poses"])}

    def _done(self, key: str) -> bool:
        return key in self.state

    def _prepare_folder(self) -> None:
        state = self.out / "adapt.json"
        if self.out.exists() and any(self.out.iterdir()) and not self.settings.resume:
            raise InputError(
                f"--out {self.out} is not empty: pass --resume to continue that adaptation, or a new folder"
            )
        if self.settings.resume and state.is_file():
            self.state = json.loads(state.read_text())
            self.state.pop("self_check", None)  # the check and the record always run on what is there
        self.out.mkdir(parents=True, exist_ok=True)

    def _save_state(self) -> None:
        (self.out / "adapt.json").write_text(json.dumps(_jsonable(self.state), indent=2) + "\n")


def _spread(items: list[Any], count: int) -> list[Any]:
    """At most ``count`` of ``items``, evenly spread."""
    if len(items) <= count:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, count).round()]


def _jsonable(value: Any) -> Any:
    return json.loads(json.dumps(value, default=str))
