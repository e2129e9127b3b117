"""Point-wise semantic segmentation networks (SeSame's painting source): :mod:`.pillar_seg`."""
