"""Torch -> ONNX export of SLPRNet with the learned sampler fused in, its parity check and model card.

Modules (``export`` imports torch, the others onnx or nothing heavy; the package itself imports
nothing, so the torch-free service can locate ``model_export/artifacts/`` through it):

- :mod:`model_export.export`: ``export_checkpoint`` (checkpoint -> verified ``.onnx`` + card),
  ``trace_to_onnx``, ``load_exportable``;
- :mod:`model_export.verified_write`: ``write_verified`` (temporary file, parity check, then the card and
  model renamed into place), ``check_target``;
- :mod:`model_export.errors`: ``ExportError``, ``ParityError``;
- :mod:`model_export.parity`: ``check_parity`` (onnxruntime vs torch eager), ``synthetic_clouds``;
- :mod:`model_export.metadata`: the ``metadata_props`` (``ModelInfo.to_metadata()`` plus provenance);
- :mod:`model_export.model_card`: the ``<stem>.card.json`` beside the model;
- :mod:`model_export.optimize`: exact graph rewrites that speed up onnxruntime;
- :mod:`model_export.triton`: a Triton / KServe model repository.

The command line is ``slprnet export`` (:mod:`slprnet.cli.export`). The shipped trained model lives in
``model_export/artifacts/slprnet.onnx`` with ``slprnet.card.json`` beside it.
"""
