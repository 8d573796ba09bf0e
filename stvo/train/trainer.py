"""The training loop: AdamW + OneCycle + gradient clipping, resumable checkpoints, CSV log, DDP.

Outputs in ``run.out``:

* ``checkpoints/last.pt``: the resumable state (weights, optimiser, scheduler, step, RNG states,
  config), written atomically every ``run.save_every`` steps, at the end and on Ctrl-C;
* ``checkpoints/weights.pth``: weights only (an STVO checkpoint, :func:`stvo.net.checkpoint.save_checkpoint`)
  with the step and the latest validation in its ``train`` entry; ``checkpoints/best.pth``: the weights
  with the lowest validation flow EPE so far;
* ``train_log.csv`` (one row per step), ``val_log.csv`` (one row per validation), ``summary.json``.

Resuming: with ``run.resume`` and ``checkpoints/last.pt`` present, training continues exactly (same
parameters, bit for bit on CPU, as an uninterrupted run: every clip is a function of the step, see
:mod:`stvo.train.clips`). When the resume state is gone but weights are not (``checkpoints/weights.pth``
or ``run.resume_from``), training continues from those weights and their recorded step with a fresh
optimiser, and says so.

Multi-process: started by ``torchrun``, each process trains on its own clips (its rank is part of
every clip's seed), gradients are averaged by DDP (gloo on CPU, nccl on CUDA); rank 0 writes files.
"""
from __future__ import annotations

import dataclasses

import csv
import json
import math
import os
import random
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from stvo.errors import InputError
from stvo.net.checkpoint import load_checkpoint, read_checkpoint_extra, read_training_state, save_checkpoint
from stvo.utils.interrupt import check_stop
from stvo.net.sam import SAMConfig, depth_to_sam_disp
from stvo.net.stvonet import STVOConfig, STVONet
from stvo.train.clips import Clip, make_clip, step_rng
from stvo.train.config import TrainConfig
from stvo.train.losses import LossWeights, sequence_loss
from stvo.train.real_scenes import check_available, load_real, parse_entries, trained_frames, val_frames
from stvo.train.scenes import Scene, find_scenes, load_scene
from stvo.train.synthetic_scenes import ensure_scenes
from stvo.train.validate import VAL_SEED_KEY, clip_metrics
from stvo.utils.atomic import atomic_path, write_text_atomic
from stvo.utils.device import pick_device

STATE_NAME = "last.pt"
WEIGHTS_NAME = "weights.pth"
BEST_NAME = "best.pth"
TRAIN_LOG = "train_log.csv"
VAL_LOG = "val_log.csv"
SUMMARY = "summary.json"
TRAIN_COLUMNS = ("step", "loss", "geo_t", "geo_r", "residual", "flow_epe", "grad_norm", "lr", "seconds")
VAL_COLUMNS = ("step", "flow_epe", "flow_epe_init", "ate", "ate_rel", "clips", "real_flow_epe", "real_ate_rel", "real_clips")
REAL_VAL_SEED_KEY = 104729  # real validation clips: a seed stream of their own (never a training step's)
TRAINING_FRAMES = "training_frames.json"
STATE_FORMAT = "stvo-train-state"
SCHEDULE_EXTRA_STEPS = 1  # OneCycle is built for steps + 1 so the last step never overruns it
ADAM_EPS = 1e-8  # DROID: Adam epsilon


@dataclass
class DistInfo:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def _init_distributed(device_req: str) -> DistInfo:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    info = DistInfo(int(os.environ["RANK"]), world, int(os.environ.get("LOCAL_RANK", "0")))
    use_cuda = pick_device(device_req).type == "cuda"
    if use_cuda:
        torch.cuda.set_device(info.local_rank)
    dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return info


def build_model(cfg: TrainConfig) -> STVONet:
    m = cfg.model
    net_cfg = STVOConfig(tpm=m.tpm, sam=m.sam, sam_depth="external" if m.sam_depth == "gt" else "ba",
                         sam_config=SAMConfig(mode=m.sam_mode))
    return STVONet(net_cfg)


def _load_scenes(cfg: TrainConfig, dist_info: DistInfo, log) -> tuple[list[Scene], list[Scene], list[Scene]]:
    d = cfg.data
    folders: list[Path] = []
    for root in d.roots:
        folders += find_scenes(root)
    h, w = (int(v) for v in d.synthetic_size)
    if dist_info.main:  # rank 0 renders what is missing; the others wait for it
        if d.synthetic_scenes > 0:
            ensure_scenes(d.cache_dir, "train", d.synthetic_scenes, seed=d.seed, frames=d.synthetic_frames,
                          height=h, width=w, progress=cfg.run.progress)
        if d.val_scenes > 0:
            ensure_scenes(d.cache_dir, "val", d.val_scenes, seed=d.seed, frames=d.synthetic_frames,
                          height=h, width=w, progress=cfg.run.progress)
    if dist_info.world > 1:
        import torch.distributed as dist
        dist.barrier()
    if d.synthetic_scenes > 0:
        folders += ensure_scenes(d.cache_dir, "train", d.synthetic_scenes, seed=d.seed, frames=d.synthetic_frames,
                                 height=h, width=w, progress=False)
    train = [load_scene(f, d.cache_dir) for f in tqdm(folders, desc="load scenes", unit="scene",
                                                       disable=not (cfg.run.progress and dist_info.main))]
    entries = parse_entries(d.real, d.real_root)
    check_available(entries, d.real_root)
    real_train = load_real(entries, "train", tuple(int(v) for v in d.image_size), d.cache_dir)
    val, real_val = load_val_scenes(cfg)
    log(f"training scenes: {len(train)} ({sum(len(s) for s in train)} frames; real: "
        f"{', '.join(f'{s.name} {len(s)}' for s in real_train) or 'none'}); validation scenes: {len(val)} synthetic, "
        f"{len(real_val)} real")
    return train + real_train, val, real_val


def load_val_scenes(cfg: TrainConfig) -> tuple[list[Scene], list[Scene]]:
    """``(synthetic validation scenes, real validation ranges)`` of a config, loaded (the synthetic
    ones rendered into ``data.cache_dir`` when missing)."""
    d = cfg.data
    h, w = (int(v) for v in d.synthetic_size)
    val_folders = ensure_scenes(d.cache_dir, "val", d.val_scenes, seed=d.seed, frames=d.synthetic_frames,
                                height=h, width=w, progress=False) if d.val_scenes > 0 else []
    entries = parse_entries(d.real, d.real_root)
    check_available(entries, d.real_root)
    real_val = load_real(entries, "val", tuple(int(v) for v in d.image_size), d.cache_dir)
    return [load_scene(f, d.cache_dir) for f in val_folders], real_val


def validation_clips(cfg: TrainConfig, val_scenes: list[Scene], real_val_scenes: list[Scene],
                     device: torch.device) -> tuple[list[Clip], list[Clip]]:
    """The fixed validation clips of a config: ``data.val_clips`` per synthetic validation scene and
    ``data.real_val_clips`` per real validation range (their seeds never a training step's).
    When the recipe trains warm clips (``data.warm_prob`` > 0) every validation clip is a warm one,
    so the curve follows the warm-started network the VO runs with ``stvo.warm_start=dis``."""
    d = cfg.data
    if d.warm_prob > 0:
        d = dataclasses.replace(d, warm_prob=1.0)
    val = [make_clip([s], step_rng(d.seed + VAL_SEED_KEY, 0, v, c), d, augment=False).to(device)
           for v, s in enumerate(val_scenes) for c in range(d.val_clips)]
    real = [make_clip([s], step_rng(d.seed + REAL_VAL_SEED_KEY, 0, v, c), d, augment=False).to(device)
            for v, s in enumerate(real_val_scenes) for c in range(d.real_val_clips)]
    return val, real


def _append_csv(path: Path, columns, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        wr = csv.DictWriter(f, fieldnames=columns)
        if new:
            wr.writeheader()
        wr.writerow({k: row.get(k, "") for k in columns})


def _truncate_csv(path: Path, columns, max_step: int) -> None:
    """Drop rows past ``max_step`` (steps logged after the last checkpoint of an interrupted run)."""
    if not path.exists():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if int(float(r["step"])) <= max_step]
    with atomic_path(path) as tmp:
        with open(tmp, "w", newline="") as f:
            wr = csv.DictWriter(f, fieldnames=columns)
            wr.writeheader()
            wr.writerows(rows)


def _term_as_interrupt():
    """Treat SIGTERM like Ctrl-C (save a resumable state, then stop); returns the undo function.

    Under the command line's interrupt policy (:mod:`stvo.utils.interrupt`) the training step is
    its unit: a signal stops the loop at the next step boundary (:func:`~stvo.utils.interrupt.check_stop`
    raises :class:`~stvo.utils.interrupt.StopRequested`, a ``KeyboardInterrupt``), exit 130 / 143.
    Without it (library use) SIGTERM raises ``KeyboardInterrupt`` where it lands."""
    import signal
    import threading

    from stvo.utils.interrupt import current

    stop = current()
    if stop.installed:
        stop.enter("training step")
        return stop.leave
    if threading.current_thread() is not threading.main_thread():
        return lambda: None

    def handler(signum, frame):
        raise KeyboardInterrupt

    old = signal.signal(signal.SIGTERM, handler)
    return lambda: signal.signal(signal.SIGTERM, old)


def param_checksum(model: torch.nn.Module) -> float:
    """A float64 fingerprint of every parameter (equal weights -> equal checksum)."""
    with torch.no_grad():
        return float(sum((p.double() * (1.0 + 1e-3 * k)).sum() for k, p in enumerate(model.parameters())))


class Trainer:
    """Runs one training configuration (see the module docstring).

    Args:
        cfg: a validated :class:`TrainConfig`.
        log: where messages go (``print`` by default; only rank 0 logs).
    """

    def __init__(self, cfg: TrainConfig, log=print) -> None:
        self.cfg = cfg
        self.dist = _init_distributed(cfg.run.device)
        self._log = log
        torch.set_num_threads(max(1, int(cfg.run.threads)))
        dev = pick_device(cfg.run.device)
        if dev.type == "cuda" and self.dist.world > 1:
            dev = torch.device("cuda", self.dist.local_rank)
        self.device = dev
        self.out = Path(cfg.run.out)
        self.ckpt_dir = self.out / "checkpoints"
        o = cfg.optim
        px = o.pixel_loss_ref_width / float(cfg.data.image_size[1]) if o.pixel_loss_ref_width > 0 else 1.0
        self.weights = LossWeights(o.w_pose, o.w_residual * px, o.w_flow * px, o.gamma)
        self.amp_dtype = None
        self.scaler = None
        if cfg.optim.amp and dev.type == "cuda":
            self.amp_dtype = torch.bfloat16 if torch.cuda.is_bf16_supported() else torch.float16
            if self.amp_dtype == torch.float16:
                self.scaler = torch.amp.GradScaler("cuda")
        elif cfg.optim.amp_cpu and dev.type == "cpu":
            self.amp_dtype = torch.bfloat16  # encoders + update operator; BA and losses stay float32

    def log(self, msg: str) -> None:
        if self.dist.main:
            self._log(msg)

    # ------------------------------------------------------------------------------------------
    def _make_optim(self, model):
        o = self.cfg.optim
        opt = torch.optim.AdamW(model.parameters(), lr=o.lr, weight_decay=o.weight_decay, eps=ADAM_EPS)
        sched = torch.optim.lr_scheduler.OneCycleLR(opt, o.lr, total_steps=o.steps + SCHEDULE_EXTRA_STEPS,
                                                    pct_start=o.pct_start, cycle_momentum=False,
                                                    anneal_strategy="linear")
        return opt, sched

    def _restore(self, model) -> tuple:
        """``(optimizer, scheduler, start_step, best_epe)`` after resuming or initialising."""
        opt, sched = self._make_optim(model)
        state_path = self.ckpt_dir / STATE_NAME
        if self.cfg.run.resume and state_path.is_file():
            st = read_training_state(state_path)
            if st.get("format") != STATE_FORMAT:
                raise InputError(f"{state_path} is not a training state written by stvo-map train")
            model.load_state_dict(st["model"])
            opt.load_state_dict(st["optimizer"])
            sched.load_state_dict(st["scheduler"])
            torch.set_rng_state(st["rng"]["torch"])
            np.random.set_state(st["rng"]["numpy"])
            random.setstate(st["rng"]["python"])
            self.log(f"resumed from {state_path} at step {st['step']}")
            return opt, sched, int(st["step"]), float(st.get("best_epe", math.inf))
        fallback = Path(self.cfg.run.resume_from) if self.cfg.run.resume_from else self.ckpt_dir / WEIGHTS_NAME
        if self.cfg.run.resume and fallback.is_file():
            step = int((read_checkpoint_extra(fallback).get("train") or {}).get("step", 0))
            load_checkpoint(fallback, model=model)
            with warnings.catch_warnings():  # stepping a fresh schedule forward before any optimiser step
                warnings.simplefilter("ignore", UserWarning)
                for _ in range(min(step, self.cfg.optim.steps)):  # the schedule continues where it was
                    sched.step()
            self.log(f"resume state not found ({state_path}): continuing from the weights {fallback} "
                     f"at step {step} with a fresh optimizer")
            return opt, sched, step, math.inf
        if self.cfg.model.init:
            _, report = load_checkpoint(self.cfg.model.init, model=model)
            self.log(f"initialised from {self.cfg.model.init}: {report.summary()}")
        return opt, sched, 0, math.inf

    def _save_state(self, model, opt, sched, step: int, best_epe: float) -> None:
        if not self.dist.main:
            return
        st = {"format": STATE_FORMAT, "step": step, "best_epe": best_epe, "config": self.cfg.to_dict(),
              "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
              "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
              "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}}
        with atomic_path(self.ckpt_dir / STATE_NAME) as tmp:
            torch.save(st, tmp)

    def _save_weights(self, model, name: str, step: int, val: dict | None) -> None:
        if self.dist.main:
            save_checkpoint(self.ckpt_dir / name, model,
                            extra={"train": {"step": step, "val": val or {}, "config": self.cfg.to_dict(),
                                             "training_frames": getattr(self, "training_frames", {})}})

    # ------------------------------------------------------------------------------------------
    def _sam_disps(self, clip: Clip):
        if not (self.cfg.model.sam and self.cfg.model.sam_depth == "gt"):
            return None
        depth = torch.where(clip.disps_gt > 0, 1.0 / clip.disps_gt.clamp(min=1e-6), torch.zeros_like(clip.disps_gt))
        return depth_to_sam_disp(depth, tuple(clip.disps_init.shape[-2:]))

    def validate(self, model, val_clips: list[Clip], real_clips: list[Clip] = ()) -> dict:
        """Mean metrics of the synthetic validation clips, plus ``real_*`` over the real ones (flow EPE
        over clips with depth), and ``real/<sequence>_ate_rel`` per real sequence."""
        model.eval()
        iters = self.cfg.run.val_iters or self.cfg.model.iters
        rows = [clip_metrics(model, c, iters, self._sam_disps(c)) for c in val_clips]
        real = [(c, clip_metrics(model, c, iters, self._sam_disps(c))) for c in real_clips]
        model.train()
        out = {}
        if rows:
            out = {k: float(np.mean([r[k] for r in rows])) for k in ("flow_epe", "flow_epe_init", "ate", "ate_rel")}
        out["clips"] = len(rows)
        if real:
            with_depth = [r for c, r in real if bool((c.disps_gt > 0).any())]
            out["real_flow_epe"] = float(np.mean([r["flow_epe"] for r in with_depth])) if with_depth else math.nan
            out["real_ate_rel"] = float(np.mean([r["ate_rel"] for _, r in real]))
            out["real_clips"] = len(real)
            for name in dict.fromkeys(c.scene for c, _ in real):
                out[f"real/{name.rsplit(':', 1)[0]}_ate_rel"] = float(np.mean([r["ate_rel"] for c, r in real if c.scene == name]))
        return out

    def train_step(self, model, opt, sched, step: int, scenes: list[Scene]) -> dict:
        cfg = self.cfg
        opt.zero_grad(set_to_none=True)
        metrics = []
        real = getattr(self, "real_train", [])
        for k in range(cfg.optim.batch):
            rng = step_rng(cfg.data.seed, self.dist.rank, step, k)
            pool = scenes
            if real and (not scenes or (cfg.data.real_share > 0 and rng.random() < cfg.data.real_share)):
                pool = [real[int(rng.integers(len(real)))]]  # every real sequence an equal share of the real clips
            clip = make_clip(pool, rng, cfg.data).to(self.device)
            out = model(clip.images, clip.poses_init, clip.disps_init, clip.intrinsics8, clip.ii, clip.jj,
                        num_steps=cfg.model.iters, no_grad_steps=cfg.model.no_grad_iters,
                        sam_disps=self._sam_disps(clip), amp_dtype=self.amp_dtype,
                        memory_light=cfg.model.corr == "on_demand",
                        warm_target=clip.warm_target, warm_ok=clip.warm_ok)
            loss, m = sequence_loss(out, clip.poses_gt, clip.disps_gt, clip.intrinsics, self.weights,
                                    occlusion_tol=cfg.data.occlusion_tol)
            loss = loss / cfg.optim.batch
            (self.scaler.scale(loss) if self.scaler else loss).backward()
            metrics.append(m)
        if self.scaler:
            self.scaler.unscale_(opt)
        gnorm = float(torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.optim.clip))
        if self.scaler:
            self.scaler.step(opt)
            self.scaler.update()
        elif math.isfinite(gnorm):
            opt.step()
        sched.step()
        row = {k: float(np.mean([m[k] for m in metrics])) for k in metrics[0]}
        row.update(grad_norm=gnorm, lr=float(sched.get_last_lr()[0]))
        return row

    def run(self) -> dict:
        cfg = self.cfg
        torch.manual_seed(cfg.data.seed)
        model = build_model(cfg).to(self.device)
        for name in cfg.model.freeze:  # held fixed: no gradients, no optimiser updates
            getattr(model, name).requires_grad_(False)
        opt, sched, step, best_epe = self._restore(model)
        scenes, val_scenes, real_val_scenes = _load_scenes(cfg, self.dist, self.log)
        if cfg.data.real_share > 0:  # real clips drawn as their own share (stvo.train.config.DataConfig.real_share)
            self.real_train = [s for s in scenes if s.frame_ids is not None]
            scenes = [s for s in scenes if s.frame_ids is None]
        if not scenes and not getattr(self, "real_train", []):
            raise InputError("no training scenes found")
        self.training_frames = trained_frames(scenes + getattr(self, "real_train", []))
        self.val_frames = val_frames(parse_entries(cfg.data.real, cfg.data.real_root))
        val_clips, real_clips = validation_clips(cfg, val_scenes, real_val_scenes, self.device)
        best_key = "real_flow_epe" if any(bool((c.disps_gt > 0).any()) for c in real_clips) else "flow_epe"
        ddp = model
        if self.dist.world > 1:
            from torch.nn.parallel import DistributedDataParallel as DDP
            ddp = DDP(model, device_ids=[self.dist.local_rank] if self.device.type == "cuda" else None,
                      find_unused_parameters=cfg.model.tpm or cfg.model.sam)
        end = cfg.optim.steps if cfg.run.max_steps <= 0 else min(cfg.optim.steps, step + cfg.run.max_steps)
        if self.dist.main:
            self.out.mkdir(parents=True, exist_ok=True)
            write_text_atomic(self.out / "config.json", json.dumps(cfg.to_dict(), indent=2) + "\n")
            _truncate_csv(self.out / TRAIN_LOG, TRAIN_COLUMNS, step)
            _truncate_csv(self.out / VAL_LOG, VAL_COLUMNS, step)
            write_text_atomic(self.out / TRAINING_FRAMES, json.dumps(
                {"training_frames": self.training_frames, "validation_frames": self.val_frames}) + "\n")
        writer = None
        if cfg.run.tensorboard and self.dist.main:
            try:
                from torch.utils.tensorboard import SummaryWriter
                writer = SummaryWriter(str(self.out / "tensorboard"))
            except Exception:  # tensorboard not installed: CSV only
                writer = None
        model.train()
        last_val = {}
        restore_term = _term_as_interrupt()
        bar = tqdm(total=end, initial=step, desc="train", unit="step", dynamic_ncols=True,
                   disable=not (cfg.run.progress and self.dist.main))
        try:
            while step < end:
                check_stop()  # Ctrl-C / SIGTERM under the command line: stop between steps
                t0 = time.perf_counter()
                row = self.train_step(ddp, opt, sched, step, scenes)
                step += 1
                row.update(step=step, seconds=time.perf_counter() - t0)
                if self.dist.main and step % max(1, cfg.run.log_every) == 0:
                    _append_csv(self.out / TRAIN_LOG, TRAIN_COLUMNS, row)
                    if writer:
                        for k in ("loss", "geo_t", "geo_r", "residual", "flow_epe", "lr"):
                            writer.add_scalar(f"train/{k}", row[k], step)
                bar.set_postfix(loss=f"{row['loss']:.3f}", epe=f"{row['flow_epe']:.2f}", s_step=f"{row['seconds']:.1f}")
                bar.update(1)
                if (val_clips or real_clips) and (step % max(1, cfg.run.val_every) == 0 or step == end) and self.dist.main:
                    last_val = self.validate(model, val_clips, real_clips)
                    _append_csv(self.out / VAL_LOG, VAL_COLUMNS, {"step": step, **last_val})
                    if writer:
                        for k in ("flow_epe", "ate", "ate_rel", "real_flow_epe", "real_ate_rel"):
                            if k in last_val:
                                writer.add_scalar(f"val/{k}", last_val[k], step)
                    msg = f"step {step}:"
                    if val_clips:
                        msg += (f" val flow EPE {last_val['flow_epe']:.3f} px, ATE {last_val['ate']:.4f} "
                                f"({100 * last_val['ate_rel']:.2f}% of path)")
                    if real_clips:
                        msg += (f"; real val flow EPE {last_val['real_flow_epe']:.3f} px, ATE "
                                f"{100 * last_val['real_ate_rel']:.2f}% of path (" + ", ".join(
                                    f"{k[5:-8]} {100 * v:.2f}%" for k, v in last_val.items() if k.startswith("real/")) + ")")
                    self.log(msg)
                    if last_val.get(best_key, math.inf) < best_epe:
                        best_epe = last_val[best_key]
                        self._save_weights(model, BEST_NAME, step, last_val)
                if step % max(1, cfg.run.save_every) == 0 or step == end:
                    self._save_state(model, opt, sched, step, best_epe)
                    self._save_weights(model, WEIGHTS_NAME, step, last_val)
        except KeyboardInterrupt:
            self._save_state(model, opt, sched, step, best_epe)
            self._save_weights(model, WEIGHTS_NAME, step, last_val)
            self.log(f"interrupted: resumable state saved at step {step} in {self.ckpt_dir / STATE_NAME}")
            raise
        finally:
            restore_term()
            bar.close()
            if writer:
                writer.close()
        checksums = [param_checksum(model)]
        if self.dist.world > 1:
            import torch.distributed as dist
            gathered = [None] * self.dist.world
            dist.all_gather_object(gathered, checksums[0])
            checksums = gathered
        summary = {"step": step, "steps_total": cfg.optim.steps, "val": last_val, "best_val_flow_epe": best_epe,
                   "training_frames": self.training_frames, "validation_frames": self.val_frames,
                   "world_size": self.dist.world, "param_checksums": checksums, "device": str(self.device)}
        if self.dist.main:
            write_text_atomic(self.out / SUMMARY, json.dumps(summary, indent=2) + "\n")
        if self.dist.world > 1:
            import torch.distributed as dist
            dist.barrier()
            dist.destroy_process_group()
        return summary
