"""Workstation side: trained checkpoint -> ONNX with the model contract (`mac-export`)."""
