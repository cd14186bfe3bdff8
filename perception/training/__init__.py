"""Training of the perception models (torch, from the optional `[train]` extra).

Never imported at run time: the runtime uses only the exported ONNX files.
"""
