"""``python -m tasks registration``: event-to-point-cloud registration (paper Sec. 4.1, Table 1).

The quick profile (the README's main job) runs end to end on a 2-core CPU:

1. synthetic E2P data (short flights revisiting one base path in one room: train 1-3, test 4
   and 6, challenging versions of 4 and 6, and a validation flight 5), generated once, checked
   to be a fair benchmark
   (test queries, retrieval oracle: :mod:`tasks.experiments.worlds`, redrawn if not) and reused
   (``runs/registration/data_*``);
2. E2P caches (FEN windows, crops, frames, frustum points) via ``tasks.data.e2p``;
3. for each representation (grayscale frame, E-Statistic, EP2T; with ``--reps all`` also
   EP2T w/o TR, left out of the default to keep the main job within its budget on 2 cores)
   an LCD model trained with its representation (EP2T's parameters train jointly);
4. retrieval evaluation: the gallery is point-cloud descriptors of the training
   trajectories' samples (their GT poses), queries are test event windows; the predicted
   pose is the top-1 gallery pose. Reported over all queries: mean/median
   RE (deg) and TE (m), success rate (TE < 0.5 m and RE < 5 deg), Recall@1/5/10 with the
   same joint threshold, runtime per query; on the normal and the challenging test split;
5. a table in the paper's layout, ``metrics.json``, ``config.json`` and figures (map points
   projected with the GT and the predicted pose over the event image).

``--protocol official-top10-min`` adds the authors' lenient figure (min RE and min TE taken
independently over the top-10 retrieved poses), labelled as such.

DeepI2P (``--frameworks lcd,deepi2p``; the default is LCD alone, to keep the main job within its
budget on a 2-core CPU) is trained with the grid representations
on the samples' scene points (map points near a position prior, inside and outside the
frustum) and evaluated by the pose stage of ``adapters.deepi2p.solver.solve_pose``: an
orientation search at the prior, then robust Levenberg-Marquardt in rotation and translation
(the inverse camera projection). The stage is calibrated per labeller on validation windows
(:func:`calibrate_pose_stage`: cell error scale, label weight; the prior's noise from the
training windows). Every row evaluates the epoch chosen on the validation split
(:mod:`tasks.experiments.registration.selection`: LCD by retrieval success, DeepI2P by its loss); a cache
without ``val.h5`` keeps the last epochs and calibrates on training windows not trained on. Both tables carry trivial references: random retrieval and the position
prior with a random heading; the DeepI2P table also the same pose stage fed the ground-truth
frustum and cell labels (its ceiling).

What the quick profile changes to fit 2 CPU cores (``Profile``; the paper profile keeps the
paper's choices): event grids are built at 64x64 (``EventBatch.downsample``: PatchNet reads
64x64 anyway), EP2T uses 8x8x3 centres and 1024 events per window, and DeepI2P + EP2T reads
the EP2T trained with LCD, frozen, instead of training a second one jointly.
"""
from __future__ import annotations

from tasks.data.fingerprint import data_fingerprint
from tasks.experiments.registration.deepi2p import CELL_GRID, DeepI2PModel
from tasks.experiments.registration.experiment import RegistrationExperiment
from tasks.experiments.registration.inputs import PointFeatureInput, RowInput, row_input
from tasks.experiments.registration.lcd import LCDModel, describe
from tasks.eval.metrics import roc_auc
from tasks.experiments.registration.metrics import cross_condition_match, reference_metrics, retrieval_metrics
from tasks.experiments.registration.pose import (PoseCalibration, calibrate_pose_stage, calibration_items, eval_pose_stage, gt_labeller, network_labeller,
                   pitch_grid, pose_stage_context, training_subset)
from tasks.experiments.registration.profile import ABLATION_FLAGS, ABLATIONS, DEEPI2P_REPS, LABELS, REPRESENTATIONS, Profile
from tasks.experiments.registration.report import format_deepi2p_table, format_table, projection_figure
from tasks.experiments.registration.run import add_parser, run

__all__ = ["ABLATIONS", "ABLATION_FLAGS", "CELL_GRID", "DEEPI2P_REPS", "DeepI2PModel", "LABELS", "LCDModel", "PoseCalibration",
           "PointFeatureInput", "Profile", "REPRESENTATIONS", "RegistrationExperiment", "RowInput", "add_parser", "calibrate_pose_stage", "calibration_items", "cross_condition_match",
           "data_fingerprint", "describe", "eval_pose_stage", "format_deepi2p_table", "format_table", "gt_labeller",
           "network_labeller", "pitch_grid", "pose_stage_context", "projection_figure", "reference_metrics", "retrieval_metrics",
           "roc_auc", "row_input", "run", "training_subset"]
