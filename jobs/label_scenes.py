"""`ray job submit` entrypoint: label many scenes (the options of `trackref3d label-bulk`).

    ray job submit --address http://HEAD:8265 -- \
        python jobs/label_scenes.py --scenes s3://bucket/scenes/ --out s3://bucket/datasets \
        --detector florence2:/models/Florence-2-large --segmenter sam2:/models/sam2.1-hiera-large --workers 8

Inside a Ray job the pipeline joins the job's cluster (RAY_ADDRESS); run directly, it starts a
local Ray on 127.0.0.1. Exit codes: 0 all scenes published or skipped, 1 a scene failed, 2 bad input.
"""

import sys

from trackref3d.cli import main

if __name__ == "__main__":
    main(["label-bulk", *sys.argv[1:]])
