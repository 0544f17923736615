"""Point-to-plane ICP engines that register many perturbed starts of one scan against one map."""
