"""Bundle adjustment: correspondences (SIFT matches or the track head's tracks) and pycolmap refinement."""
