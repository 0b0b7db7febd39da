"""The labeller service: answers preference queries (scripted today; vlm and human plug in here)."""
