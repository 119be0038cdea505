"""The experiments on the stack: the pipeline (BC, controls, DAgger, memory), compare, the spatial probe, re-encoding,
the expert's evaluation, reports, videos and TensorBoard runs of them."""
