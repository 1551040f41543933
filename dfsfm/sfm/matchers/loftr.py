"""The LoFTR family: LoFTR (kornia) and EfficientLoFTR (efficientloftr-inference), from local
checkpoints."""

from __future__ import annotations

import copy
import sys
import warnings

from .base import COARSE_STRIDE, PairMatcher, _luma, _split_batch
from .weights import _load_checkpoint_into, _read_bytes, _require_weights


# ---- LoFTR family ----------------------------------------------------------------------------
class LoFTRMatcher(PairMatcher):
    """LoFTR (Sun et al., CVPR 2021) from kornia, with a local checkpoint.

    Grayscale input (ITU-R 601 luma), sides multiples of 8. `weights` is a ``.ckpt``/``.pth`` file
    holding a ``state_dict`` entry or a plain state dict (``matcher.`` prefixes are stripped);
    loading is strict. Use ``temp_bug_fix: true`` for the ``indoor_new`` checkpoint.

    ``coarse_only: true`` stops after coarse matching (paper Sec. 3.1: the coarse-level matches of
    a detector-free matcher are already quantized): both points of a match are coarse cell
    positions, ``8 * (col, row) - 0.5`` of the network input in the project frame. Otherwise image
    0's point is the coarse position and image 1's is refined by the fine stage (<= 4 px off it).
    Score: the coarse dual-softmax confidence; `min_score` is LoFTR's coarse threshold ``thr``.
    """

    name = "loftr"
    resize_multiple = COARSE_STRIDE

    def __init__(self, name: str | None = None, device: str = "cpu", weights: str | None = None,
                 resize_max: int | None = 640, min_score: float = 0.2, coarse_only: bool = False,
                 temp_bug_fix: bool = False, batch_size: int = 2):
        import kornia.feature as KF
        from kornia.feature.loftr.loftr import default_cfg

        data = _read_bytes(_require_weights(weights, "LoFTR"), "matcher.weights")
        super().__init__(name=name, device=device, resize_max=resize_max, min_score=min_score,
                         batch_size=batch_size, weight_files=[data], coarse_only=bool(coarse_only),
                         temp_bug_fix=bool(temp_bug_fix))
        self.coarse_only = bool(coarse_only)
        config = copy.deepcopy(default_cfg)
        config["match_coarse"]["thr"] = self.min_score
        config["coarse"]["temp_bug_fix"] = bool(temp_bug_fix)
        self.net = KF.LoFTR(pretrained=None, config=config)
        _load_checkpoint_into(self.net, data, weights)
        self.net.to(self.device).eval()

    def _match_group(self, images0, images1):
        x0, scale0 = self._prepare(images0)
        x1, scale1 = self._prepare(images1)
        g0, g1 = _luma(x0), _luma(x1)
        if self.coarse_only:
            k0, k1, conf, bids = self._coarse(g0, g1)
        else:
            out = self.net({"image0": g0, "image1": g1})
            k0, k1, conf, bids = out["keypoints0"], out["keypoints1"], out["confidence"], out["batch_indexes"]
        return _split_batch(self, k0, k1, conf, bids, len(images0), scale0, scale1)

    def _coarse(self, g0, g1):
        """Coarse stage of kornia's LoFTR: backbone, coarse transformer, dual-softmax matching.

        g0, g1: (B, 1, h, w). Returns kpts0, kpts1 (M, 2) at ``8 * cell`` (reference frame),
        confidence (M,), batch index (M,).
        """
        import torch

        net = self.net
        stride_c, stride_f = net.config["resolution"]
        if g0.shape == g1.shape:
            both = net.extract_features(torch.cat([g0, g1], dim=0))
            f0, f1 = both["coarse"][:len(g0)], both["coarse"][len(g0):]
        else:
            f0, f1 = net.extract_features(g0)["coarse"], net.extract_features(g1)["coarse"]
        data = {"bs": f0.size(0), "stride_c": stride_c, "stride_f": stride_f,
                "hw0_c": f0.shape[2:], "hw1_c": f1.shape[2:]}
        c0 = f0.permute(0, 2, 3, 1).reshape(f0.size(0), -1, f0.size(1)).contiguous()
        c1 = f1.permute(0, 2, 3, 1).reshape(f1.size(0), -1, f1.size(1)).contiguous()
        c0, c1 = net.loftr_coarse(c0, c1, None, None)
        net.coarse_matching(c0, c1, data, mask_c0=None, mask_c1=None)
        return data["mkpts0_c"], data["mkpts1_c"], data["mconf"], data["m_bids"]


class EfficientLoFTRMatcher(PairMatcher):
    """EfficientLoFTR (Wang et al., CVPR 2024), package efficientloftr-inference, local checkpoint.

    Grayscale input, sides multiples of 32. `weights` as for `LoFTRMatcher` (strict loading); the
    RepVGG blocks are then fused for inference (`reparameterize`). ``coarse_only`` returns the
    coarse-level matches (``8 * cell - 0.5`` of the network input), computed without the fine stage.
    Score: coarse dual-softmax confidence; `min_score` is the coarse threshold.

    The package imports ``kornia.utils.grid``, which kornia 0.9 no longer has; the constructor
    calls `register_kornia_grid_alias` first.
    """

    name = "eloftr"
    resize_multiple = 32

    def __init__(self, name: str | None = None, device: str = "cpu", weights: str | None = None,
                 resize_max: int | None = 640, min_score: float = 0.2, coarse_only: bool = False,
                 reparameterize: bool = True, batch_size: int = 2):
        data = _read_bytes(_require_weights(weights, "EfficientLoFTR"), "matcher.weights")
        register_kornia_grid_alias()
        from efficientloftr_inference import LoFTR, full_config, reparameter

        super().__init__(name=name, device=device, resize_max=resize_max, min_score=min_score,
                         batch_size=batch_size, weight_files=[data], coarse_only=bool(coarse_only))
        self.coarse_only = bool(coarse_only)
        npe_long_side = max(832, self.resize_max or 832)
        self.net = LoFTR(config=full_config(coarse_threshold=self.min_score, npe_long_side=npe_long_side))
        _load_checkpoint_into(self.net, data, weights)
        if reparameterize:
            reparameter(self.net)
        self.net.to(self.device).eval()

    def _match_group(self, images0, images1):
        x0, scale0 = self._prepare(images0)
        x1, scale1 = self._prepare(images1)
        g0, g1 = _luma(x0), _luma(x1)
        with warnings.catch_warnings():
            # the package opens torch.autocast(device_type="cuda"), which warns on CPU-only builds
            warnings.filterwarnings("ignore", message=".*CUDA is not available.*")
            if self.coarse_only:
                data = self._coarse(g0, g1)
                k0, k1 = data["mkpts0_c"], data["mkpts1_c"]
            else:
                data = {"image0": g0, "image1": g1}
                self.net(data)
                k0, k1 = data["mkpts0_f"], data["mkpts1_f"]
        return _split_batch(self, k0, k1, data["mconf"], data["m_bids"], len(images0), scale0, scale1)

    def _coarse(self, g0, g1) -> dict:
        """Backbone, coarse transformer and coarse matching of EfficientLoFTR; returns its data dict."""
        import torch
        from einops import rearrange

        net = self.net
        data = {"bs": g0.size(0), "hw0_i": g0.shape[2:], "hw1_i": g1.shape[2:]}
        if g0.shape == g1.shape:
            f0, f1 = net.backbone(torch.cat([g0, g1], dim=0))["feats_c"].split(g0.size(0))
        else:
            f0, f1 = net.backbone(g0)["feats_c"], net.backbone(g1)["feats_c"]
        mul = net.config["resolution"][0] // net.config["resolution"][1]
        data.update({"hw0_c": f0.shape[2:], "hw1_c": f1.shape[2:],
                     "hw0_f": [f0.shape[2] * mul, f0.shape[3] * mul],
                     "hw1_f": [f1.shape[2] * mul, f1.shape[3] * mul]})
        f0, f1 = net.loftr_coarse(f0, f1, None, None)
        net.coarse_matching(rearrange(f0, "n c h w -> n (h w) c"), rearrange(f1, "n c h w -> n (h w) c"),
                            data, mask_c0=None, mask_c1=None)
        return data


def register_kornia_grid_alias() -> None:
    """Provide ``kornia.utils.grid.create_meshgrid`` (gone in kornia 0.9) for efficientloftr-inference.

    Registers a module of that name holding ``kornia.geometry.create_meshgrid`` unless one exists.
    """
    import types

    import kornia.geometry

    if "kornia.utils.grid" not in sys.modules:
        grid = types.ModuleType("kornia.utils.grid")
        grid.create_meshgrid = kornia.geometry.create_meshgrid
        sys.modules["kornia.utils.grid"] = grid
