"""The jobs users come for: batch correction, video, the demo, reports."""
