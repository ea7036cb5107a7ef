"""BEVDepth-style detector modules (image backbone, FPN, camera-aware DepthNet, view transform, BEV encoder,
CenterPoint head) built on the Warp geometry ops. Import submodules directly, e.g.
``from dgbev_warp.model.detector import BEVDepthDetector``; the settings (``DetectorConfig``, ``DetectorDims``) are
in the torch-free :mod:`.settings`."""
