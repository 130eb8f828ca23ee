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
# Streams the in-process decoder must not get wrong (8 frames, 96x64, a test pattern moving over a gradient):
# - gray.mp4: monochrome (4:0:0) H.264; gray_ffmpeg/ is ffmpeg's decoding (grey, no colour).
# - rot90.mp4 / rot180.mp4 / rot270.mp4: the 4:2:0 stream with a display matrix (`-display_rotation`, counter-
#   clockwise degrees), muxed with -c copy; rot*_ffmpeg/ are ffmpeg's autorotated frames 0 and 7.
# - high10.mp4, yuv422.mp4, yuv444.mp4, interlaced.mp4: High 10, High 4:2:2, High 4:4:4 and field-coded
#   (PAFF/MBAFF) streams, which OpenH264 does not decode: they go to ffmpeg, or are refused with what to do.
SRC="gradients=s=96x64:r=25:seed=5:speed=0.05,format=rgb24[bg];testsrc2=s=24x20:r=25,format=rgb24[fg];[bg][fg]overlay=x='10+4*n':y='8+2*n'"
x264() { "$FFMPEG" -hide_banner -loglevel error -y -f lavfi -i "$SRC" -frames:v 8 -c:v libx264 "$@"; }
x264 -pix_fmt gray "$OUT/gray.mp4"
x264 -pix_fmt yuv420p "$TMP/plain.mp4"
x264 -pix_fmt yuv420p10le "$OUT/high10.mp4"
x264 -pix_fmt yuv422p "$OUT/yuv422.mp4"
x264 -pix_fmt yuv444p "$OUT/yuv444.mp4"
x264 -pix_fmt yuv420p -flags +ildct+ilme "$OUT/interlaced.mp4"
rm -rf "$OUT/gray_ffmpeg" && mkdir "$OUT/gray_ffmpeg"
"$FFMPEG" -hide_banner -loglevel error -i "$OUT/gray.mp4" -compression_level 9 -start_number 0 "$OUT/gray_ffmpeg/%06d.png"
for deg in 90 180 270; do
  "$FFMPEG" -hide_banner -loglevel error -y -display_rotation "$deg" -i "$TMP/plain.mp4" -c copy "$OUT/rot$deg.mp4"
  rm -rf "$OUT/rot${deg}_ffmpeg" && mkdir "$OUT/rot${deg}_ffmpeg"
  "$FFMPEG" -hide_banner -loglevel error -i "$OUT/rot$deg.mp4" -vf "select='eq(n\,0)+eq(n\,7)'" -fps_mode passthrough \
    -compression_level 9 -frame_pts 1 "$OUT/rot${deg}_ffmpeg/%06d.png"
done
