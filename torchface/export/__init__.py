"""Writers of results: CSV, glTF animation, preview video, figures, HTML report."""
