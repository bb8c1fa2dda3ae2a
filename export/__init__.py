"""Export of the trained Depth-CNN to ONNX (``vo-export``), its self-check, and int8 / fp16 variants.

Modules: :mod:`export.onnx` (export, metadata, self-check), :mod:`export.quantize` (int8, fp16),
:mod:`export.frames` (check / calibration frames), :mod:`export.variants` (speed and depth change),
:mod:`export.cli_export` (the command). Needs the ``train`` extra (torch, onnx); the run time
(``vo/``) only reads the exported file.
"""
