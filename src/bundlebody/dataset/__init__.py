"""The paper's data engine: folders of videos (or keypoint files) in, a selected pseudo-labelled 3D dataset out.

- :mod:`.inputs`: finding the inputs (files, folders, manifests), their fingerprints, the clips they split into;
- :mod:`.selection`: which tracks become training data (crowded, short, E_norm), the paper's section 5 rule;
- :mod:`.schema`: the Parquet tables (columns, units, schema version);
- :mod:`.job`: one clip, start to end, in memory (detect or read -> track -> fit -> rows);
- :mod:`.store`: committing a clip's rows atomically, and compiling committed rows into the dataset;
- :mod:`.engine`: the driver on Ray (one task per clip, retries, progress, resume);
- :mod:`.stats`: the paper's Table 3 counts and the E_norm histogram of a dataset.
"""
