"""The data that evaluation and training share: the sources in the shared data folder, their splits, and the
labelled 72x40 windows drawn from them (numpy and cv2 only, no torch).

- window: the canonical detection window's geometry (the network's input and the part targets' nominal places);
- loaders: where the data folder is, and the Market-1501, INRIA and negative-frame loaders with their splits;
- windowsets: WindowSet and the draws of positives, negatives and misaligned people from the loaded sources.
"""
