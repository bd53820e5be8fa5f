#!/usr/bin/env bash
# Fetch the public sources of the captures that transcamp's tests and benchmarks read, for a user
# who is online (nothing here runs in the tests). The layout is the one the project expects:
#
#   DEST/fox/                  instant-ngp's fox (NeRF transforms.json + images/)
#   DEST/kitti_seq1/           frames 0-50 of KITTI odometry sequence 06 (poses.txt, calib.txt, image_l/)
#   DEST/7scenes/stairs/       7-Scenes Stairs as published; DEST/7scenes_sample/stairs/: 3 frames of each
#                              of its 4 sequences, as the tests read them
#   DEST/poses_only/           KITTI 00 and 06 trajectories, 7-Scenes pose tables, TUM fr1/xyz ground truth
#   DEST/robotcar_sdk/         the RobotCar SDK's camera models and extrinsics
#   DEST/NAME/                 a nerfstudio capture (with NERFSTUDIO_CAPTURE=NAME; needs `ns-download-data`)
#
# Usage:   scripts/get_data.sh [DEST] [PART ...]      PART: fox kitti 7scenes tum robotcar nerfstudio
# DEST defaults to data/ in the repository, where the packaged `fox` and `kitti` configs look. The
# tests and `transcamp bench` read ../shared/data: `scripts/get_data.sh ../shared/data`, or give
# `transcamp bench accuracy --data DEST`. Parts default to all but nerfstudio.
#
# Licences are the owners' (several are non-commercial): KITTI asks you to register at
# https://www.cvlibs.net/datasets/kitti/eval_odometry.php and accept its terms before downloading;
# 7-Scenes is Microsoft Research's (https://www.microsoft.com/en-us/research/project/rgb-d-dataset-7-scenes/).
# The roof and bird captures of BENCHMARKS.md have no public source this script knows of; the
# Cambridge Landmarks pose tables (poses_only/cambridge) are written from scenes you downloaded
# yourself, from https://www.repository.cam.ac.uk/handle/1810/251342 and its sibling records, when
# CAMBRIDGE_DIR names the folder holding them.
set -euo pipefail

REPO="$(cd "$(dirname "$0")/.." && pwd)"
DEST="${1:-$REPO/data}"
[ $# -gt 0 ] && shift
PARTS=("$@")
[ ${#PARTS[@]} -gt 0 ] || PARTS=(fox kitti 7scenes tum robotcar)
PY="${PYTHON:-$REPO/.venv/bin/python}"
[ -x "$PY" ] || PY=python3

KITTI_URL=https://s3.eu-central-1.amazonaws.com/avg-kitti
SEVEN_SCENES_URL=https://download.microsoft.com/download/2/8/5/28564B23-0828-408F-8631-23B1EFF1DAC8
TUM_URL=https://cvg.cit.tum.de/rgbd/dataset/freiburg1/rgbd_dataset_freiburg1_xyz.tgz
FOX_REPO=https://github.com/NVlabs/instant-ngp
ROBOTCAR_REPO=https://github.com/ori-mrg/robotcar-dataset-sdk

mkdir -p "$DEST"
DEST="$(cd "$DEST" && pwd)"
WORK="$(mktemp -d)"
trap 'rm -rf "$WORK"' EXIT

need() {
    for tool in "$@"; do
        command -v "$tool" >/dev/null || { echo "get_data.sh: $tool is needed; install it first" >&2; exit 2; }
    done
}

fetch() {  # fetch URL FILE: download once, keep it (a rerun resumes)
    if [ ! -s "$2" ]; then
        echo "[get_data] $1"
        curl -fL --retry 3 -C - -o "$2.part" "$1"
        mv "$2.part" "$2"
    fi
}

get_fox() {
    need git
    git clone --quiet --depth 1 --filter=blob:none --sparse "$FOX_REPO" "$WORK/instant-ngp"
    git -C "$WORK/instant-ngp" sparse-checkout set data/nerf/fox
    mkdir -p "$DEST/fox"
    cp -r "$WORK/instant-ngp/data/nerf/fox/transforms.json" "$WORK/instant-ngp/data/nerf/fox/images" "$DEST/fox/"
}

get_kitti() {
    need curl unzip
    local zips="$DEST/.downloads/kitti"
    mkdir -p "$zips" "$DEST/kitti_seq1/image_l" "$DEST/poses_only/kitti"
    echo "[get_data] KITTI odometry: the grey images are 22 GB; only sequence 06's first 51 frames are kept"
    fetch "$KITTI_URL/data_odometry_poses.zip" "$zips/data_odometry_poses.zip"
    fetch "$KITTI_URL/data_odometry_calib.zip" "$zips/data_odometry_calib.zip"
    fetch "$KITTI_URL/data_odometry_gray.zip" "$zips/data_odometry_gray.zip"
    unzip -oq "$zips/data_odometry_poses.zip" 'dataset/poses/00.txt' 'dataset/poses/06.txt' -d "$WORK/kitti"
    unzip -oq "$zips/data_odometry_calib.zip" 'dataset/sequences/06/calib.txt' -d "$WORK/kitti"
    unzip -oq "$zips/data_odometry_gray.zip" 'dataset/sequences/06/image_0/0000[0-4][0-9].png' \
        'dataset/sequences/06/image_0/000050.png' -d "$WORK/kitti"
    cp "$WORK"/kitti/dataset/sequences/06/image_0/*.png "$DEST/kitti_seq1/image_l/"
    cp "$WORK/kitti/dataset/sequences/06/calib.txt" "$DEST/kitti_seq1/calib.txt"
    head -n 51 "$WORK/kitti/dataset/poses/06.txt" > "$DEST/kitti_seq1/poses.txt"
    cp "$WORK/kitti/dataset/poses/00.txt" "$WORK/kitti/dataset/poses/06.txt" "$DEST/poses_only/kitti/"
}

get_7scenes() {
    need curl unzip
    local zips="$DEST/.downloads/7scenes" scenes="${SEVEN_SCENES:-stairs}" scene seq
    mkdir -p "$zips" "$DEST/7scenes" "$DEST/poses_only/7scenes"
    for scene in $scenes; do  # SEVEN_SCENES="chess fire heads office pumpkin redkitchen stairs" for all
        fetch "$SEVEN_SCENES_URL/$scene.zip" "$zips/$scene.zip"
        unzip -oq "$zips/$scene.zip" -d "$DEST/7scenes"
        for seq in "$DEST/7scenes/$scene"/seq-*.zip; do
            unzip -oq "$seq" -d "$DEST/7scenes/$scene" && rm "$seq"
        done
    done
    "$PY" - "$DEST" "$scenes" <<'EOF'
"""7-Scenes pose tables (scene,split,seq,img_path,t1,t2,t3,q1..q4: camera-to-world, w first) and the
tests' sample: frames 0-2 of each Stairs sequence, colour as JPEG."""
import csv, shutil, sys
from pathlib import Path

import cv2
from transcamp.datasets import load_dataset

dest, scenes = Path(sys.argv[1]), sys.argv[2].split()
for scene in scenes:
    ds = load_dataset("7scenes", dest / "7scenes", scene=scene)
    for split in ("train", "test"):
        with open(dest / "poses_only" / "7scenes" / f"{scene}_{split}.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["scene", "split", "seq", "img_path", "t1", "t2", "t3", "q1", "q2", "q3", "q4"])
            for f in ds.split(split):
                w.writerow([scene, split, f.sequence, f"{scene}/{f.name}", *map(float, f.t), *map(float, f.q)])
src = dest / "7scenes" / "stairs"
if src.is_dir():
    out = dest / "7scenes_sample" / "stairs"
    for name in ("TrainSplit.txt", "TestSplit.txt"):
        out.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / name, out / name)
    for seq in sorted(src.glob("seq-*")):
        (out / seq.name).mkdir(exist_ok=True)
        for i in range(3):
            stem = f"frame-{i:06d}"
            shutil.copy(seq / f"{stem}.pose.txt", out / seq.name / f"{stem}.pose.txt")
            shutil.copy(seq / f"{stem}.depth.png", out / seq.name / f"{stem}.depth.png")
            image = cv2.imread(str(seq / f"{stem}.color.png"))
            cv2.imwrite(str(out / seq.name / f"{stem}.color.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 30])
EOF
}

get_tum() {
    need curl tar
    mkdir -p "$DEST/.downloads" "$DEST/poses_only/tum"
    fetch "$TUM_URL" "$DEST/.downloads/rgbd_dataset_freiburg1_xyz.tgz"
    tar -xzf "$DEST/.downloads/rgbd_dataset_freiburg1_xyz.tgz" -C "$WORK" rgbd_dataset_freiburg1_xyz/groundtruth.txt
    cp "$WORK/rgbd_dataset_freiburg1_xyz/groundtruth.txt" "$DEST/poses_only/tum/freiburg1_xyz-groundtruth.txt"
}

get_robotcar() {
    need git
    git clone --quiet --depth 1 "$ROBOTCAR_REPO" "$WORK/robotcar-sdk"
    mkdir -p "$DEST/robotcar_sdk"
    cp -r "$WORK/robotcar-sdk/models" "$WORK/robotcar-sdk/extrinsics" "$DEST/robotcar_sdk/"
}

get_nerfstudio() {
    need ns-download-data
    : "${NERFSTUDIO_CAPTURE:?set NERFSTUDIO_CAPTURE to a capture name (ns-download-data nerfstudio --help lists them)}"
    ns-download-data nerfstudio --capture-name "$NERFSTUDIO_CAPTURE" --save-dir "$WORK/ns"
    mkdir -p "$DEST/$NERFSTUDIO_CAPTURE"
    cp -r "$WORK/ns/nerfstudio/$NERFSTUDIO_CAPTURE/." "$DEST/$NERFSTUDIO_CAPTURE/"
}

get_cambridge_tables() {  # pose tables from Cambridge scenes already on disk (values as published)
    mkdir -p "$DEST/poses_only/cambridge"
    local list scene split
    for list in "$CAMBRIDGE_DIR"/*/dataset_t*.txt; do
        scene="$(basename "$(dirname "$list")")"
        split="$(basename "$list" .txt)"; split="${split#dataset_}"
        {
            echo "scene,split,seq,img_path,t1,t2,t3,q1,q2,q3,q4"
            tail -n +4 "$list" | awk -v s="$scene" -v p="$split" \
                'NF == 8 { split($1, a, "/"); printf "%s,%s,%s,%s/%s,%s,%s,%s,%s,%s,%s,%s\n", s, p, a[1], s, $1, $2, $3, $4, $5, $6, $7, $8 }'
        } > "$DEST/poses_only/cambridge/${scene}_${split}.csv"
    done
}

for part in "${PARTS[@]}"; do
    case "$part" in
        fox|kitti|7scenes|tum|robotcar|nerfstudio) "get_$part" ;;
        *) echo "get_data.sh: unknown part '$part' (fox kitti 7scenes tum robotcar nerfstudio)" >&2; exit 2 ;;
    esac
done
[ -z "${CAMBRIDGE_DIR:-}" ] || get_cambridge_tables
[ -f "$DEST/README.md" ] || printf '# Captures fetched by scripts/get_data.sh\n\nSee BENCHMARKS.md for their protocols.\n' \
    > "$DEST/README.md"
echo "[get_data] done: $DEST"
