"""Type stubs of the extension module (python/src/lib.rs)."""
from typing import Optional

import numpy as np
import numpy.typing as npt

def extract_array(image: npt.NDArray[np.float32], features: str = "sift", max_keypoints: int = 2048,
                 resize: Optional[int] = None, root_sift: bool = False,
                 contrast_threshold: Optional[float] = None) -> dict[str, np.ndarray]: ...
def extract_file(path: str, features: str = "sift", max_keypoints: int = 2048,
                 resize: Optional[int] = None, root_sift: bool = False,
                 contrast_threshold: Optional[float] = None,
                 ignore_exif: bool = False) -> dict[str, np.ndarray]: ...
def find_homography(p0: npt.NDArray[np.float64], p1: npt.NDArray[np.float64],
                    threshold: float = 3.0, seed: int = 0, estimator: str = "lo-ransac"
                    ) -> Optional[tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]]: ...
def find_fundamental(p0: npt.NDArray[np.float64], p1: npt.NDArray[np.float64],
                     threshold: float = 1.0, seed: int = 0, estimator: str = "lo-ransac"
                     ) -> Optional[tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_]]]: ...
def find_pose(p0: npt.NDArray[np.float64], p1: npt.NDArray[np.float64],
              k0: npt.NDArray[np.float64], k1: npt.NDArray[np.float64], threshold: float = 1.0,
              seed: int = 0, estimator: str = "lo-ransac"
              ) -> Optional[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64],
                                  npt.NDArray[np.bool_]]]: ...
def matcher_names() -> list[tuple[str, Optional[str]]]: ...
def default_matcher(features: str) -> str: ...
def extractor_names() -> list[str]: ...
DEFAULT_MAX_KEYPOINTS: int
def list_images(images: str) -> list[str]: ...
def tune_allocator() -> bool: ...
def collection_pairs(images: str, out: str, pairs: str = "exhaustive", features: str = "sift",
                     max_keypoints: int = 2048, resize: Optional[int] = None,
                     root_sift: bool = False,
                     contrast_threshold: Optional[float] = None, ignore_exif: bool = False,
                     vocabulary: Optional[str] = None) -> list[tuple[str, str]]: ...
def extract_collection(images: str, out: str, names: list[str], features: str = "sift",
                       max_keypoints: int = 2048, resize: Optional[int] = None,
                       root_sift: bool = False,
                       contrast_threshold: Optional[float] = None, ignore_exif: bool = False) -> int: ...
def match_collection(images: str, out: str, matcher: "RawMatcher", pairs: str = "exhaustive",
                     features: str = "sift", shard: tuple[int, int] = (0, 1),
                     max_keypoints: int = 2048, resize: Optional[int] = None,
                     root_sift: bool = False,
                     contrast_threshold: Optional[float] = None, ignore_exif: bool = False,
                     vocabulary: Optional[str] = None) -> tuple[int, int]: ...

class RawMatcher:
    def __init__(self, name: str, ratio: Optional[float] = None,
                 threshold: Optional[float] = None, dense: bool = False) -> None: ...
    @property
    def name(self) -> str: ...
    @property
    def descriptor_dim(self) -> Optional[int]: ...
    def match_arrays(self, kp0: npt.NDArray[np.float32], sc0: npt.NDArray[np.float32],
                     desc0: npt.NDArray[np.float32], size0: tuple[int, int],
                     kp1: npt.NDArray[np.float32], sc1: npt.NDArray[np.float32],
                     desc1: npt.NDArray[np.float32], size1: tuple[int, int]
                     ) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.float32]]: ...
