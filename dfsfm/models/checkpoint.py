"""Refiner checkpoints: loading a `train.py` checkpoint (or the compact exported form the project
ships) into a `MultiViewRefiner`, and exporting a training checkpoint to the compact form.

The compact form is a torch file ``{"net_config": {...}, "state_dict": {...}, "metrics": {...}}``
holding only the network (no optimizer state); `train.py` checkpoints store the network
configuration in ``hyper_parameters["net_config"]`` and the weights under ``state_dict["net.*"]``.
"""

from __future__ import annotations

from pathlib import Path

import torch

DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "weights" / "refiner_disk.pt"


class CheckpointError(ValueError):
    """A checkpoint that is missing or was not written by train.py / export_checkpoint."""


def _refused_global(error: Exception) -> str:
    """The object a weights-only load refused, from torch's message (e.g. 'posix.system')."""
    import re

    m = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(error))
    return f"refused: {m.group(1)}" if m else "refused an object"


def _read(path: Path, option: str) -> tuple[dict, dict]:
    """(network configuration, network state dict) of either checkpoint form."""
    if not path.is_file():
        raise CheckpointError(f"{option}={path}: no such checkpoint")
    import pickle

    try:
        # tensors and plain containers only: a file that holds other objects is refused unread, so
        # that loading a checkpoint never runs code from it
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as e:
        if "global" not in str(e).lower():  # not a pickle of objects: not a checkpoint at all
            raise CheckpointError(f"{option}={path}: not a readable torch checkpoint ({e})") from e
        raise CheckpointError(f"{option}={path}: not a trusted checkpoint: it holds objects other than tensors "
                              f"and plain containers, which are not loaded ({_refused_global(e)})") from e
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same message
        raise CheckpointError(f"{option}={path}: not a readable torch checkpoint ({e})") from e
    if not isinstance(ckpt, dict):
        raise CheckpointError(f"{option}={path}: not a refiner checkpoint")
    if "net_config" in ckpt:  # the compact form
        return dict(ckpt["net_config"]), dict(ckpt["state_dict"])
    net_cfg = dict((ckpt.get("hyper_parameters") or {}).get("net_config") or {})
    if not net_cfg or "state_dict" not in ckpt:
        raise CheckpointError(f"{option}={path}: no net_config in the checkpoint (not written by train.py?)")
    state = {k[len("net."):]: v for k, v in ckpt["state_dict"].items() if k.startswith("net.")}
    return net_cfg, state


def load_refiner(path: str | Path | None = None, option: str = "ckpt"):
    """The `MultiViewRefiner` (eval mode, CPU) of a checkpoint; `None` loads the shipped one.
    `option` names the config key in error messages."""
    from .refiner import build_refiner

    path = DEFAULT_CHECKPOINT if path is None else Path(str(path)).expanduser()
    net_cfg, state = _read(path, option)
    net_cfg.pop("_target_", None)
    net = build_refiner(**{**net_cfg, "pretrained": False})
    try:
        net.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise CheckpointError(f"{option}={path}: weights do not fit the stored network configuration ({e})") from e
    return net.eval()


def init_weights(net, path: str | Path, option: str = "init_from") -> list[str]:
    """Load the weights of checkpoint `path` (either form) into `net` to start a training run from
    them (fine-tuning): every weight the checkpoint has must fit `net`; the ones it lacks (a
    transformer added to a refiner trained without one) keep their initialisation and are returned."""
    path = Path(str(path)).expanduser()
    _, state = _read(path, option)
    own = net.state_dict()
    unknown = sorted(set(state) - set(own))
    misfit = sorted(k for k in set(state) & set(own) if tuple(state[k].shape) != tuple(own[k].shape))
    if unknown or misfit:
        what = (f"weights the network does not have: {', '.join(unknown[:4])}" if unknown else
                f"weights of another shape: {', '.join(f'{k} {tuple(state[k].shape)} vs {tuple(own[k].shape)}' for k in misfit[:3])}")
        raise CheckpointError(f"{option}={path}: does not fit the configured network ({what}); "
                              f"model.net must match the checkpoint's network but for added parts")
    net.load_state_dict(state, strict=False)
    return sorted(set(own) - set(state))


def save_refiner(state_dict: dict, net_config: dict, dst: str | Path, metrics: dict | None = None) -> Path:
    """Write the compact form (network configuration, weights, metrics) to `dst` atomically."""
    import os

    net_config = {k: v for k, v in dict(net_config).items() if k != "_target_"}
    dst = Path(str(dst))
    dst.parent.mkdir(parents=True, exist_ok=True)
    tmp = dst.with_name(dst.name + ".tmp")
    torch.save({"net_config": net_config, "state_dict": {k: v.detach().clone() for k, v in state_dict.items()},
                "metrics": dict(metrics or {})}, tmp)
    os.replace(tmp, dst)
    return dst


def export_checkpoint(src: str | Path, dst: str | Path, metrics: dict | None = None) -> Path:
    """Write the compact form of training checkpoint `src` to `dst`."""
    net_cfg, state = _read(Path(str(src)), "src")
    return save_refiner(state, net_cfg, dst, metrics)


def main(argv=None) -> int:
    """`python -m dfsfm.models.checkpoint TRAIN_CKPT OUT.pt`: export a train.py checkpoint."""
    import argparse
    import sys

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("src", help="a checkpoint written by train.py (e.g. .../checkpoints/best-*.ckpt)")
    ap.add_argument("dst", help="the compact checkpoint to write (network configuration + weights)")
    args = ap.parse_args(argv)
    try:
        out = export_checkpoint(args.src, args.dst)
    except CheckpointError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(f"{out}: {out.stat().st_size / 2 ** 20:.2f} MB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
