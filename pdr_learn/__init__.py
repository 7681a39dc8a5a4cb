"""pdr_learn: the differentiable filter replica, the adapter network, training and ONNX export (torch)."""
