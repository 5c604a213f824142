"""``--matcher learned``: the GeGS-PCR network (``gegs.model``) as a drop-in for the training-free
matcher (the :class:`~gegs.registration.matching.Matcher` contract): it returns the same
:class:`~gegs.registration.matching.Matches` (positions of its point level) plus the attention maps of
every self/cross layer for the debugger. The weights come from the checkpoint shipped in the package unless ``model.weights`` names
another; the network's own config travels in the checkpoint.
"""

from __future__ import annotations

import numpy as np
import torch

from gegs.registration.matching import Matches


class LearnedMatcher:
    name = "learned"

    def __init__(self, mcfg, sp_voxel: float, device: str = "cpu") -> None:
        from gegs.errors import ConfigError, InputError
        from gegs.model.checkpoint import load_model

        try:
            self.net, self.mcfg, self.meta = load_model(mcfg.weights or None, device)
        except InputError as e:  # a config names the weights: say which field
            raise ConfigError(f"config model.weights: {e}") from None
        # inference-time knobs come from the user's config; the architecture from the checkpoint
        for k in ("superpoint_top_k", "max_superpoint_matches", "point_threshold", "attention_top_k",
                  "point_matching", "global_matches", "embedding_table"):
            setattr(self.mcfg, k, getattr(mcfg, k))
        if self.net.embedding is not None and self.net.embedding.table != self.mcfg.embedding_table:
            self.net.embedding.use_table(self.mcfg.embedding_table)  # evaluation, not weights (issue #22)
        self.sp_voxel = sp_voxel
        self.device = device

    def __call__(self, src, tgt) -> Matches:
        from gegs.model.inputs import prepare_side

        m = self.mcfg
        fs, s_in = prepare_side(src, m, self.sp_voxel)
        ft, t_in = prepare_side(tgt, m, self.sp_voxel)
        s_in, t_in = s_in.to(self.device), t_in.to(self.device)
        with torch.inference_mode():
            out = self.net(s_in, t_in, record_top_k=m.attention_top_k)
            mo = self.net.match(out, s_in, t_in, top_k=m.superpoint_top_k, max_matches=m.max_superpoint_matches,
                                threshold=m.point_threshold, points=m.point_matching)
        npy = lambda x: x.detach().cpu().numpy()  # noqa: E731
        src_idx, tgt_idx = npy(mo.src_idx).astype(np.int64), npy(mo.tgt_idx).astype(np.int64)
        ps, pt = npy(s_in.points), npy(t_in.points)
        S = npy(mo.score_matrix)
        k = min(8, S.shape[1])
        sim_idx = np.argsort(-S, axis=1)[:, :k]
        matches = Matches(
            sp_src=npy(mo.sp_src).astype(np.int64), sp_tgt=npy(mo.sp_tgt).astype(np.int64),
            sp_scores=npy(mo.sp_scores).astype(np.float32), src_idx=src_idx, tgt_idx=tgt_idx,
            scores=npy(mo.scores).astype(np.float32), group=npy(mo.group).astype(np.int64),
            src_xyz=ps[src_idx], tgt_xyz=pt[tgt_idx], sim_topk_idx=sim_idx,
            sim_topk=np.take_along_axis(S, sim_idx, 1).astype(np.float32),
            attention=[(a.layer, a.kind, a.side, npy(a.key_idx).astype(np.int64), npy(a.weights).astype(np.float32))
                       for a in out.attention],
        )
        if m.global_matches:
            from gegs.geometry.features import DescribedCloud
            from gegs.registration.matching import add_global_matches

            d = lambda x: DescribedCloud(npy(x.points), None, None, npy(x.desc))  # noqa: E731
            matches = add_global_matches(matches, d(s_in), d(t_in))
        return matches
