"""Probe-segmentation data and training (issue 5, thesis 2.3.3 and 3.3.4).

- `generate`: domain-randomised twin frames with head and shaft masks (lustwin-seg format).
- `format`: the dataset format's constants and readers.
- `pipelines`: the two semi-synthetic pipelines as map-style datasets (cut-and-paste, and
  head rendering at a sampled 5-DoF pose).
- `augment`: the training augmentations.
- `model`, `train`: the network and `lustwin train-seg` (torch, imported only when run).
- `figures`: the overlays of docs/segmentation.md.

Inference lives in `algorithms.segmentation` (onnxruntime only).
"""
