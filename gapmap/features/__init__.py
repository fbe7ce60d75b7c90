"""Feature front-end (Python driver over OpenCV / torch, numpy out): extraction, matching, robust
similarity with its covariance, and the descriptor bank for visual-similarity search."""

from ._bank import DescriptorBank
from ._covariance import similarity_covariance
from ._extract import BACKENDS, Extractor, downscale, make_extractor, preprocess
from ._index import SimilarityIndex, index_settings, make_similarity_index
from ._loop import loop_config
from ._matching import match_descriptors
from ._msac import fit_similarity_lstsq, fit_similarity_msac
from ._pair import match_pair, pair_overlap
from ._photometric import refine_link, refine_loop_link
from ._prior import match_pair_prior, predict_pair
from ._surf_ldb import SurfLdbDetector
from ._track import anchor_points, track_similarity
from ._types import Features, PairResult

__all__ = [
    "BACKENDS", "DescriptorBank", "Extractor", "Features", "PairResult", "fit_similarity_lstsq",
    "fit_similarity_msac", "loop_config", "make_extractor", "match_descriptors", "match_pair", "match_pair_prior",
    "predict_pair", "pair_overlap", "preprocess", "downscale", "refine_link", "refine_loop_link",
    "similarity_covariance", "SimilarityIndex", "index_settings", "make_similarity_index", "SurfLdbDetector",
    "anchor_points", "track_similarity",
]
