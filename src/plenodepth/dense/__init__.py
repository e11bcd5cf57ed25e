"""Dense depth: align a monocular relative inverse-depth prior to sparse metric depth."""
