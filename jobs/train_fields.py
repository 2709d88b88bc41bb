"""`ray job submit` entrypoint: train one referring field per published scene (the options of `trackref3d train-bulk`).

    ray job submit --address http://HEAD:8265 -- \
        python jobs/train_fields.py --datasets s3://bucket/datasets/default --gpus-per-task 1

Fields go to <datasets>/_fields/<scene id>/field.pt unless --out says otherwise. Exit codes: 0
all trained or skipped, 1 a scene failed, 2 bad input.
"""

import sys

from trackref3d.cli import main

if __name__ == "__main__":
    main(["train-bulk", *sys.argv[1:]])
