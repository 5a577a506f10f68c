"""rl-zoo-style YAML configs, shipped inside the package as ``sb3_dora.zoo_configs``."""
