"""Model runtime and artifacts (ONNX depth and flow networks).

Empty until the model-layer issue lands: the geometry core's seam for it is
``dfvo_core.sources.base.DepthSource`` / ``FlowSource``. Imports point inward: ``models`` may use
``dfvo_core``, never ``service``.
"""
