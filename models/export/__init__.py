"""PyTorch definitions of the DF-VO networks and their ONNX converters (optional extra ``torch``).

The definitions are written from the architecture descriptions (parameter manifests and the
reference notes), with the CUDA-only correlation expressed in standard ops so that they export to
ONNX and run on any ONNX Runtime provider.
"""
