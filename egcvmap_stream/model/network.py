"""The Trip-Aware Transformer: encoder, optional segmentation branch, and one of two decoders."""

from __future__ import annotations

import torch
from torch import nn

from egcvmap_stream.errors import ModelError
from egcvmap_stream.model.anchors import AnchoredDecoder
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.decoder import HierarchicalDecoder, Predictions, SegmentationBranch
from egcvmap_stream.model.encoder import TripAwareEncoder
from egcvmap_stream.model.features import ModelInputs


class TripAwareTransformer(nn.Module):
    """``forward(ModelInputs) -> Predictions``; anchored configurations need ``inputs.anchors``."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.encoder = TripAwareEncoder(config)
        self.segmentation = SegmentationBranch(config) if config.segmentation else None
        self.decoder: HierarchicalDecoder | AnchoredDecoder
        if config.query_mode == "anchored":
            self.decoder = AnchoredDecoder(config)
        else:
            self.decoder = HierarchicalDecoder(config)

    def forward(self, inputs: ModelInputs) -> Predictions:
        encoded = self.encoder(inputs.trips)
        memory, memory_mask = encoded.tokens, encoded.mask
        seg_logits = None
        if self.segmentation is not None:
            seg_logits, fg_tokens = self.segmentation(encoded)
            memory = torch.cat([memory, fg_tokens], dim=1)
            fg_mask = torch.ones(fg_tokens.shape[:2], dtype=torch.bool, device=memory.device)
            memory_mask = torch.cat([memory_mask, fg_mask], dim=1)
        if isinstance(self.decoder, AnchoredDecoder):
            if inputs.anchors is None:
                raise ModelError("an anchored model needs cluster anchors in its inputs")
            layers, corners = self.decoder(inputs.anchors, memory, memory_mask)
            return Predictions(layers, inputs.anchors.mask, corners, seg_logits, inputs.anchors.support)
        layers = self.decoder(memory, memory_mask)
        b, q = layers[-1].logits.shape[:2]
        mask = torch.ones((b, q), dtype=torch.bool, device=memory.device)
        return Predictions(layers, mask, None, seg_logits, None)
