"""Looking at runs: meshcat playback in the browser (:mod:`.playback`) and the paper-style
figures (:mod:`.figures`)."""
