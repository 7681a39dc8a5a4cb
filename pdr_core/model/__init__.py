"""The learned parts: the ONNX model contract and runtime (:mod:`.adapter`) and the learned velocity measurement
with its input windows and the phone-orientation yaw aiding (:mod:`.velocity`). Imports the filter, never I/O."""
