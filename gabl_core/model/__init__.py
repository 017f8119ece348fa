"""The GABL torch model (needs torch): presets, encoders, Transformer, heads, losses."""
