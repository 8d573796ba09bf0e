"""Global optimization after the VO: relocalization across tracking losses, loop closure, a Sim(3)
pose graph and a global bundle adjustment over the keyframes (docs/global_optimization.md).

The VO is odometry: it chains frame to frame, so a lost frame breaks the trajectory into
segments and revisiting a place does not correct the drift. This stage takes the VO's keyframes
(:class:`~stvo.vo.keyframe_set.KeyframeSet`) and every frame's pose and:

1. extracts SIFT features per keyframe (:mod:`.features`, OpenCV, RootSIFT);
2. retrieves candidate pairs by VLAD global descriptors over a vocabulary trained on the run's own
   keyframes, indexed with faiss (:mod:`.retrieval`);
3. verifies each candidate by PnP RANSAC (poselib) on the VO's keyframe depths, both ways, with the
   scale from the two keyframes' depths: a relative Sim(3) (:mod:`.verify`);
4. places each segment after a cut (a lost frame, :mod:`.segments`) by its relocalization edges,
   solves a Sim(3) pose graph of the odometry and the verified edges with gtsam (:mod:`.pose_graph`),
   then a global bundle adjustment over the keyframes' feature tracks (:mod:`.bundle`);
5. re-poses every ordinary frame relative to its keyframe (:mod:`.stage`).

:func:`optimize_run` does it on a run folder (raw VO outputs kept beside the corrected ones).
"""
from stvo.globalopt.config import GlobalOptConfig
from stvo.globalopt.stage import GlobalOptResult, global_optimize

__all__ = ["GlobalOptConfig", "GlobalOptResult", "global_optimize"]
