"""The Trip-Aware Transformer (pure torch): features, encoder, decoders, matching, losses, training."""
