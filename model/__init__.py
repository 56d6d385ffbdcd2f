"""The bundled FFB6D: its stage table, input pipeline, network, trainer, pose estimation and
evaluation."""
