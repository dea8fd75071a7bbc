"""DeepI2P (Li and Lee, CVPR 2021) as E2PNet uses it: the classification network
(:mod:`.network`), the cell labels and the coarse pose search over them (:mod:`.solver`),
and the Gauss-Newton pose refinement (:mod:`.pose`)."""
