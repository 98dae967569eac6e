"""legau_min: a readable, CPU-runnable reference for LEGAU-style category-level 6D pose estimation.

Modules, in reading order:
- geometry:   camera, pose, quaternion, 6D-rotation and Umeyama geometry (the README's "Conventions")
- categories: the category registry (symmetry, front, sizes, mean sizes, prompts)
- shapes:     procedural category meshes in the NOCS frame, and `load_mesh` for your own files
- render:     a vectorised CPU z-buffer mesh renderer (rgb, depth, mask, NOCS)
- text:       the shipped category text embeddings
- data:       samples, the on-disk dataset, `Batch` and its collate
- splat:      a pure-torch differentiable Gaussian splatter (its fast path: splat_fast; .ply files: ply)
- encoder:    the frozen image encoder and its PCA (pretraining and the probe: encoder_train)
- model:      the LEGAU model in one file
- losses, metrics, checkpoints, train, evaluate, predict, viz: training, evaluation, prediction and plotting
"""

__version__ = "0.1.0"
