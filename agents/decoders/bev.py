"""BEV decoder: the causal transformer over features that include the egocentric top-down map encoding.

Why the same transformer: in the bev arch the map is built from depth and pose (`agents.bev_map`) and
encoded into h_t by the encoder's `BevMapEncoder` (so replayed features carry it); the decoder attends over
the history of those map-augmented features, as the BEV-based ObjectNav models the paper benchmarks do.
"""

from __future__ import annotations

from .transformer import TransformerDecoder


class BevDecoder(TransformerDecoder):
    """`TransformerDecoder` whose `feature_dim` includes the encoder's map part (`map_dim` of it).

    Examples:
        >>> import torch
        >>> dec = BevDecoder(640, map_dim=128, d_model=64, num_heads=4, ff_dim=128)
        >>> dec(torch.zeros(2, 5, 640), {}).shape
        torch.Size([2, 5, 6])
    """

    def __init__(self, feature_dim: int, *, map_dim: int, **kwargs):
        if not 0 < map_dim < feature_dim:
            raise ValueError(f"map_dim {map_dim} must be a part of feature_dim {feature_dim}")
        super().__init__(feature_dim, **kwargs)
        self.map_dim = map_dim
