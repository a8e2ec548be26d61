"""Drawing: plots.py is the only importer of matplotlib, video.py the only importer of cv2."""
