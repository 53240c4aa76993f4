"""The CrowdSurfer baseline's networks (a VQ-VAE over Bernstein coefficients and a PixelCNN prior over its codes,
conditioned on an observation embedding); the planner around them is `crowdfm.planning.crowdsurfer_planner`."""
