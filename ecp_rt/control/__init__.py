"""Controllers stepping at the loop rate (the paper's filter and regulator, the baselines),
references and trajectories, learned contact edges, and the registry of controllers by name."""
