"""What refinement did, for a user to act on: pairs matched, tracks, registered views, the path taken
(BA or mapper) and why, the reprojection error before and after, and the views left as predicted."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class RefineReport:
    refined: list  # view names whose cameras were refined (registered)
    dropped: list  # view names neither path registered: their predicted cameras are kept
    inliers: dict  # name -> observations in the final model
    tracks: int  # 3-D points of the final model
    reproj_before_px: float  # median reprojection error of the final observations, predicted cameras
    reproj_after_px: float  # the same observations, refined cameras
    source: str = "SIFT"  # where the correspondences came from: "SIFT" or "track head"
    path: str = "none"  # "BA", "BA + mapper", "mapper", "mapper (COLMAP's intrinsics)" or "none"
    # agreeing_pairs, ..., candidates {name: [views, observations, mean reprojection px]}, chosen
    criterion: dict = dataclasses.field(default_factory=dict)
    pairs_matched: int = 0
    pairs_verified: int = 0
    scale: float = 1.0  # of the Sim(3) that brought the refined cameras into the prediction's frame
    cameras: dict = dataclasses.field(default_factory=dict)  # name -> {"model", "params"} (original pixels)
    error: str | None = None  # why pycolmap gave nothing, when it failed
    seconds: float = 0.0

    @classmethod
    def empty(cls, names, source: str) -> RefineReport:
        return cls([], list(names), dict.fromkeys(names, 0), 0, float("nan"), float("nan"), source)

    def to_json(self) -> dict:
        nan_free = lambda x: None if isinstance(x, float) and not np.isfinite(x) else x  # noqa: E731
        out = {k: nan_free(v) for k, v in dataclasses.asdict(self).items()}
        out["criterion"] = {k: nan_free(v) for k, v in self.criterion.items()}  # candidates: plain lists
        return out

    def _why(self) -> str:
        c = self.criterion
        if not c.get("pairs_compared"):
            return "no verified view pair to compare the prediction with"
        share = f"{100 * c['agreeing_pairs']:.0f} % of the inliers of {c['pairs_compared']} verified view pairs"
        return (f"{share} fit the predicted cameras (relative rotation within {c['agree_rot_deg']:g}°, epipolar "
                f"error within {c['agree_deg']:g}°; BA from the prediction needs {100 * c['agree_min']:.0f} %)")

    def lines(self) -> list[str]:
        total = len(self.refined) + len(self.dropped)
        if not self.refined:
            why = f"pycolmap failed ({self.error})" if self.error else (
                f"no view registered: {self.pairs_verified} of {self.pairs_matched} view pairs verified")
            return [f"bundle adjustment: {why}; the predicted cameras are kept"]
        how = {"BA": "bundle adjustment from the predicted cameras",
               "BA + mapper": "bundle adjustment from the predicted cameras, the rest by COLMAP's mapper",
               "mapper": "COLMAP's incremental mapper (from the predicted intrinsics)",
               "mapper (COLMAP's intrinsics)": "COLMAP's incremental mapper (from COLMAP's own focal length guess)"
               }[self.path]
        tried = "; ".join(f"{k} ({v[0]} views, {v[1]} observations, {v[2]:.2f} px)"
                          for k, v in self.criterion.get("candidates", {}).items())
        out = [f"bundle adjustment: {len(self.refined)} of {total} views registered by {how}",
               f"  BA from the prediction {'tried' if 'BA' in self.path or 'BA' in tried else 'not tried'}: "
               f"{self._why()}",
               f"  chosen: {self.criterion.get('chosen', self.path)}, of {tried} (the most views; then, of those "
               f"within 10 % of the most observations, BA if within 25 % of the lowest reprojection error, else "
               f"the lowest from COLMAP's intrinsics, else the lowest)",
               f"  {self.pairs_matched} view pairs matched, {self.pairs_verified} verified, {self.tracks} tracks "
               f"({self.source}); median reprojection error {self.reproj_before_px:.2f} px (predicted cameras) -> "
               f"{self.reproj_after_px:.2f} px"]
        if self.dropped:
            out.append(f"  kept the predicted camera (not registered) for: {', '.join(self.dropped)}")
        return out
