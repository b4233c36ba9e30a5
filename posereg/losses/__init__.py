"""Training losses: on the Sinkhorn assignment map (:mod:`.assignment`, DCP) and IDAM's (:mod:`.idam`)."""

from posereg.losses.assignment import choose_symmetry, nll_loss, soft_pose, svd_loss
from posereg.losses.idam import idam_loss

__all__ = ["choose_symmetry", "idam_loss", "nll_loss", "soft_pose", "svd_loss"]
