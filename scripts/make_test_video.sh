#!/bin/sh
# Regenerates tests/data/video/ (committed; the tests never run ffmpeg). Needs an ffmpeg with libx264, e.g. the
# one in the `imageio-ffmpeg` wheel: FFMPEG=$(python3 -c 'import imageio_ffmpeg as f; print(f.get_ffmpeg_exe())')
set -eu
FFMPEG=${FFMPEG:-ffmpeg}
OUT=${1:-tests/data/video}
TMP=$(mktemp -d)
trap 'rm -rf "$TMP"' EXIT
mkdir -p "$OUT" "$TMP/src"
# 30 generated frames, 320x180: a moving gradient with a 48x40 test pattern moving by (+5, +2) px a frame.
"$FFMPEG" -hide_banner -loglevel error -f lavfi -i \
  "gradients=s=320x180:r=25:seed=7:speed=0.03,format=rgb24[bg];testsrc2=s=48x40:r=25,format=rgb24[fg];[bg][fg]overlay=x='40+5*n':y='50+2*n'" \
  -frames:v 30 "$TMP/src/%03d.png"
# x264 defaults: High profile with B-frames, BT.601 limited range (no colour description in the stream).
"$FFMPEG" -hide_banner -loglevel error -y -framerate 25 -i "$TMP/src/%03d.png" -c:v libx264 -pix_fmt yuv420p "$OUT/clip.mp4"
rm -rf "$OUT/clip_ffmpeg" && mkdir "$OUT/clip_ffmpeg"
"$FFMPEG" -hide_banner -loglevel error -i "$OUT/clip.mp4" -compression_level 9 -pred mixed -start_number 0 "$OUT/clip_ffmpeg/%06d.png"
for n in $(seq 0 29); do echo "$((40 + 5 * n)),$((50 + 2 * n)),48,40"; done >"$OUT/groundtruth.txt"
# 6 frames tagged BT.709 limited range in the SPS (video_signal_type), decoded by ffmpeg with that matrix.
"$FFMPEG" -hide_banner -loglevel error -y -f lavfi -i "gradients=s=160x96:r=25:seed=3:speed=0.05" -frames:v 6 \
  -c:v libx264 -pix_fmt yuv420p -colorspace bt709 -color_primaries bt709 -color_trc bt709 -color_range tv "$OUT/clip_bt709.mp4"
rm -rf "$OUT/clip_bt709_ffmpeg" && mkdir "$OUT/clip_bt709_ffmpeg"
"$FFMPEG" -hide_banner -loglevel error -i "$OUT/clip_bt709.mp4" -compression_level 9 -start_number 0 "$OUT/clip_bt709_ffmpeg/%06d.png"
