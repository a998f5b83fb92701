"""freepath: free-path detection from stereo disparity maps."""
