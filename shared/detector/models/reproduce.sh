#!/bin/bash
# Reproduces shared/detector/models/signs.pt + signs.onnx (see README.md beside this file).
#   bash shared/detector/models/reproduce.sh [WORKDIR]     (from the repository root; WORKDIR default /tmp/det_work)
# Seeds: training worlds 1-3, 5-8, 10-12, 14-39; validation 4; held-out test 9 (README tables) and 13
# (tests/test_detector_heldout.py); driven worlds 41-55 (choices) and 56-64 (stage I's test). Training starts
# from the model shipped at git 92f44f8.
set -euo pipefail
W=${1:-/tmp/det_work}; D=$W/data; V=$W/views; S=.venv/bin/scenefix-sitl; T=.venv/bin/scenefix-detector
N="names: [road_sign, shop_sign, ground_vehicle]"
mkdir -p "$D" "$V"
fine_tune_and_ship() {  # TAG DATA_YAML EPOCHS LR: from the shipped signs.pt, cut boxes kept (--min-visible 0);
  # then the thresholds on val with the shipped size floor, and the ONNX export
  $T train --data $2 --out $W/signs_$1.pt --init shared/detector/models/signs.pt --epochs $3 --imgsz 640,480 \
    --crop 256,192 --batch 8 --lr $4 --seed 0 --val-max 400 --repeat-threshold 0.4 --threads 1 \
    --min-side road_sign=12,shop_sign=12 --min-side-after-augment --min-visible 0
  cp $W/signs_$1.pt shared/detector/models/signs.pt
  $T calibrate --model shared/detector/models/signs.pt --data $2 --min-side road_sign=10,shop_sign=11
  $T export --model shared/detector/models/signs.pt --out shared/detector/models/signs.onnx
}
eval_test_sets() {  # the shipped model on the seed-9 test sets; plots in $W/plots_<tag>_<set>
  for s in all all_ground street_ground occluded_ground dark_ground all_uav; do
    $T eval --model shared/detector/models/signs.onnx --data $D/test_$s.yaml --plots $W/plots_$1_$s
  done
}

# 1. driven scenarios (every 4th frame labelled by the simulator's label rule)
for seed in 1 2 3 5 6 7; do for p in street occluded dark; do
  $S scenario --out $D/tr_${p}_${seed} --seed $seed --duration-s 60 --altitude-m 50 --preset $p --ground-fps 5 \
    --uav-fps 2.5 --no-survey -q
done; done
for p in street occluded dark; do
  $S scenario --out $D/val_${p}_4 --seed 4 --duration-s 30 --altitude-m 50 --preset $p --ground-fps 5 --uav-fps 2.5 \
    --no-survey -q
  $S scenario --out $D/test_${p}_9 --seed 9 --duration-s 60 --altitude-m 50 --preset $p --ground-fps 5 --uav-fps 5 \
    --no-survey -q
done
# 2. still views at every approach of every intersection (all of a world's road signs)
i=0; for seed in 1 2 3 5 6 7 8 10 11 12 14 15; do
  p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  .venv/bin/python -m sitl.simviews --out $V/v${seed}_$p --seed $seed --preset $p
done
for p in street dark; do .venv/bin/python -m sitl.simviews --out $V/val4_$p --seed 4 --preset $p; done
# 2b. (stage C) more views of the same worlds at six other pans, presets one on from 2.'s; seed 4's in all presets
P6=-50,-30,-10,10,30,50; i=1; for seed in 1 2 3 5 6 7 8 10 11 12 14 15; do
  p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  .venv/bin/python -m sitl.simviews --out $W/views_c/w${seed}_$p --seed $seed --preset $p --pans=$P6
done
for p in street occluded dark; do .venv/bin/python -m sitl.simviews --out $W/views_c/val4_$p --seed 4 --preset $p --pans=$P6; done
.venv/bin/python -m sitl.simviews --out $W/views_c/val4_occluded_p5 --seed 4 --preset occluded

# 3. data.yaml files
{ echo "path: $D"; echo "train:"
  for seed in 1 2 3 5 6 7; do for p in street occluded dark; do echo "  - tr_${p}_${seed}/labels/images"; done; done
  echo "val:"; for p in street occluded dark; do echo "  - val_${p}_4/labels/images"; done; echo "$N"; } > $D/train.yaml
{ echo "path: $W"; echo "train:"
  for seed in 1 2 3 5 6 7; do for p in street occluded dark; do echo "  - data/tr_${p}_${seed}/labels/images"; done; done
  for v in v10_occluded v11_dark v12_street v14_occluded v15_dark v1_street v2_occluded v3_dark v5_street v6_occluded \
    v7_dark v8_street; do echo "  - views/$v/images"; done  # this order (the sample order)
  echo "val:"; for p in street occluded dark; do echo "  - data/val_${p}_4/labels/images"; done
  echo "  - views/val4_street/images"; echo "  - views/val4_dark/images"; echo "$N"; } > $W/train_b.yaml
{ echo "path: $W"; sed -n '/^train:/,/^val:/p' $W/train_b.yaml | sed '$d'
  for v in w1_occluded w2_dark w3_street w5_occluded w6_dark w7_street w8_occluded w10_dark w11_street w12_occluded \
    w14_dark w15_street; do echo "  - views_c/$v/images"; done
  sed -n '/^val:/,/^names/p' $W/train_b.yaml | sed '$d'
  for v in val4_street val4_occluded val4_dark val4_occluded_p5; do echo "  - views_c/$v/images"; done; echo "$N"; } > $W/train_c.yaml
for p in street occluded dark; do for v in ground uav; do
  ls $D/test_${p}_9/labels/images/*/${v}_*.jpg > $D/test_${p}_$v.txt
  printf "path: $D\ntest: test_${p}_$v.txt\n$N\n" > $D/test_${p}_$v.yaml
done; done
for v in ground uav; do cat $D/test_*_$v.txt > $D/test_all_$v.txt; printf "path: $D\ntest: test_all_$v.txt\n$N\n" > $D/test_all_$v.yaml; done
printf "path: $D\ntest:\n  - test_street_9/labels/images\n  - test_occluded_9/labels/images\n  - test_dark_9/labels/images\n$N\n" > $D/test_all.yaml

# 4. training: A = the previous model fine-tuned on the relabelled scenarios; B = A on scenarios + views; C below
git show 92f44f8:shared/detector/models/signs.pt > $W/init_92f44f8.pt
$T train --data $D/train.yaml --out $W/stageA.pt --init $W/init_92f44f8.pt --epochs 5 --imgsz 640,480 \
  --crop 256,192 --batch 8 --lr 2e-3 --seed 0 --val-max 120 --repeat-threshold 0.4 --threads 1 \
  --min-side road_sign=12,shop_sign=12
$T train --data $W/train_b.yaml --out $W/signs_b.pt --init $W/stageA.pt --epochs 3 --imgsz 640,480 \
  --crop 256,192 --batch 8 --lr 1.5e-3 --seed 0 --val-max 160 --repeat-threshold 0.4 --threads 1 \
  --min-side road_sign=12,shop_sign=12
# C = B (as shipped before 2026-12-13) on B's data + the views of 2b., with the size rule applied after augmentation
$T train --data $W/train_c.yaml --out $W/signs_c.pt --init $W/signs_b.pt --epochs 5 --imgsz 640,480 \
  --crop 256,192 --batch 8 --lr 1e-3 --seed 0 --val-max 240 --repeat-threshold 0.4 --threads 1 \
  --min-side road_sign=12,shop_sign=12 --min-side-after-augment
# (train ends by choosing per-class confidence thresholds at the F1 peak on the whole val split)

# 5. ship: detections under 10 px (road_sign) / 11 px (shop_sign) per 640 px are dropped (a little under the labels'
#    12 px, for the box-size error there; chosen on val), thresholds re-chosen with that filter on val; then measure
cp $W/signs_c.pt shared/detector/models/signs.pt
$T calibrate --model shared/detector/models/signs.pt --data $W/train_c.yaml --min-side road_sign=10,shop_sign=11
$T export --model shared/detector/models/signs.pt --out shared/detector/models/signs.onnx
eval_test_sets c
# 6. the held-out still views of the test worlds (README "Held-out still views"): every road sign of seeds 9 and 13
for s in 9 13; do for p in street occluded dark; do
  .venv/bin/python -m sitl.simviews --out $W/heldout/h${s}_$p --seed $s --preset $p
  $T eval --model shared/detector/models/signs.onnx --data $W/heldout/h${s}_$p/data.yaml --split train
done; done

# 7. stage H (shipped from the evening of 2026-12-13 until stage I, step 9): C fine-tuned on more worlds, driven
#    frames and views of the driven frames' hard road-sign cases, with cut boxes kept
# 7a. 12 more training worlds (16-27): still views at the standard pans and 60 s drives, presets in turn
i=0; for seed in 16 17 18 19 20 21 22 23 24 25 26 27; do
  p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  .venv/bin/python -m sitl.simviews --out $W/views_d/x${seed}_$p --seed $seed --preset $p
  $S scenario --out $W/data_d/tr_${p}_${seed} --seed $seed --duration-s 60 --altitude-m 50 --preset $p --ground-fps 5 \
    --uav-fps 2.5 --no-survey -q
done
# 7b. the 12 training worlds again, views at the distances of the driven frames' misses: 14-17 m before the
#     intersection (road signs cut by the frame's edge) and 34-42 m (road signs 16-12 px tall); presets two on
i=0; for seed in 1 2 3 5 6 7 8 10 11 12 14 15; do
  p=$(echo dark street occluded | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  .venv/bin/python -m sitl.simviews --out $W/views_g/g${seed}_$p --seed $seed --preset $p --pans=-10,0,10,20 \
    --distances 14,16,17,34,38,42
done
# 7c. 180 s drives of the validation world: val frames with road signs in them
for p in street occluded dark; do
  $S scenario --out $W/val_long_${p}_4 --seed 4 --duration-s 180 --altitude-m 50 --preset $p --ground-fps 5 \
    --uav-fps 2.5 --no-survey -q
done
# 7d. data.yaml: C's training data + 7a. + 7b.; C's val + 7c. (this order: the sample order)
{ echo "path: $W"; sed -n '/^train:/,/^val:/p' $W/train_c.yaml | sed '$d'
  for seed in 16 17 18 19 20 21 22 23 24 25 26 27; do
    p=$(echo street occluded dark | cut -d' ' -f$(((seed - 16) % 3 + 1))); echo "  - views_d/x${seed}_$p/images"; done
  for x in dark_18 dark_21 dark_24 dark_27 occluded_17 occluded_20 occluded_23 occluded_26 street_16 street_19 \
    street_22 street_25; do echo "  - data_d/tr_$x/labels/images"; done
  i=0; for seed in 1 2 3 5 6 7 8 10 11 12 14 15; do
    p=$(echo dark street occluded | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1)); echo "  - views_g/g${seed}_$p/images"; done
  sed -n '/^val:/,/^names/p' $W/train_c.yaml | sed '$d'
  for p in street occluded dark; do echo "  - val_long_${p}_4/labels/images"; done; echo "$N"; } > $W/train_h.yaml
# 7e. train from C as shipped by 5.; --min-visible 0: a box cut by a crop border stays a positive while the size rule
#     keeps it, as the labels keep a sign cut by the frame's edge
fine_tune_and_ship h $W/train_h.yaml 4 7e-4
# 8. measure: step 5's and 6's evaluations again, and the driven frames of fresh worlds (README "Driven frames"):
#    worlds 41-46 chose the model, 47-55 are its test
eval_test_sets h
.venv/bin/python -m benchmarks.detector_drives --seeds 41-46 --work $W/drives
.venv/bin/python -m benchmarks.detector_drives --seeds 47-55 --work $W/drives
# 9. stage I (shipped since the night of 2026-12-13): H fine-tuned on H's data + 240 s drives of 12 more worlds
#    (28-39, presets in turn, the driven frames' own distribution); chosen on the driven worlds 41-55, tested on 56-64
# 9a. the drives (ground 5 fps, every 4th frame labelled; UAV 0.5 fps)
i=0; for seed in 28 29 30 31 32 33 34 35 36 37 38 39; do
  p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  $S scenario --out $W/data_i/dr_${p}_$seed --seed $seed --duration-s 240 --altitude-m 50 --preset $p --ground-fps 5 \
    --uav-fps 0.5 --no-survey -q
done
# 9b. data.yaml: H's training data + 9a. (this order); H's val
{ echo "path: $W"; sed -n '/^train:/,/^val:/p' $W/train_h.yaml | sed '$d'
  i=0; for seed in 28 29 30 31 32 33 34 35 36 37 38 39; do
    p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1)); echo "  - data_i/dr_${p}_$seed/labels/images"; done
  sed -n '/^val:/,/^names/p' $W/train_h.yaml | sed '$d'; echo "$N"; } > $W/train_i.yaml
# 9c. train from H as shipped by 7., 3 epochs at lr 5e-4; calibrate and export as before (H kept for step 10)
cp shared/detector/models/signs.onnx $W/signs_h.onnx
fine_tune_and_ship i $W/train_i.yaml 3 5e-4
# 10. measure: the test sets, and the driven frames (README "Stage I"; H beside I): worlds 41-55 chose it, 56-64
#     are its test (the renders of 41-55 are step 8's)
eval_test_sets i
for seeds in 41-55 56-64; do
  .venv/bin/python -m benchmarks.detector_drives --seeds $seeds --work $W/drives --model $W/signs_h.onnx \
    --model shared/detector/models/signs.onnx
done

# 11. stage R (issue #22, 2026-12-20): real photos beside the simulator. Data: ../shared/data/real_signs (README there;
#     read-only, never copied into the repository): GTSDB (free to use, cite Houben et al., IJCNN 2013) and the
#     SignBoard-Detection photos (MIT, vodailuong2510/SignBoard-Detection); models/README.md "Real photos".
#     Fixed split by image: GTSDB 00000-00479 train / 00480-00599 val; signboards IMG_0001-0144 train / 0145-0180 val.
#     Simulator data: a SUBSET of the earlier stages' (views of 6 training worlds, one 60 s drive, seed 4's views
#     for val): regenerating all of steps 1-9 takes hours on 2 cores.
R=${REAL_SIGNS:-../shared/data/real_signs}; WR=$W/stage_r
.venv/bin/python -m shared.detector.realdata --src "$R" --out $WR/real --seed 0
i=0; for seed in 1 2 3 5 6 7; do
  p=$(echo street occluded dark | cut -d' ' -f$((i % 3 + 1))); i=$((i + 1))
  .venv/bin/python -m sitl.simviews --out $WR/sim/v${seed}_$p --seed $seed --preset $p
done
for p in street dark; do .venv/bin/python -m sitl.simviews --out $WR/sim/val4_$p --seed 4 --preset $p; done
for x in street_28; do
  $S scenario --out $WR/sim/dr_$x --seed ${x#*_} --duration-s 60 --altitude-m 50 --preset ${x%_*} --ground-fps 5 \
    --uav-fps 2.5 --no-survey -q
done
{ echo "path: $WR"; echo "train:"
  for d in gtsdb_train_tiles gtsdb_train_full signboards_train_street signboards_train; do echo "  - real/$d/images"; done
  for v in v1_street v2_occluded v3_dark v5_street v6_occluded v7_dark; do echo "  - sim/$v/images"; done
  for x in street_28; do echo "  - sim/dr_$x/labels/images"; done
  echo "val:"; for d in gtsdb_val_tiles signboards_val_street; do echo "  - real/$d/images"; done
  for p in street dark; do echo "  - sim/val4_$p/images"; done; echo "$N"; } > $WR/train_r.yaml
# 11b. train from stage I (the model at git 0c479d0), 4 epochs; thresholds: the sign classes on the real val split and
#      seed 4's views together (GTSDB tiled), ground_vehicle on a 30 s drive of seed 4 (untiled)
git show 0c479d0:shared/detector/models/signs.pt > $WR/init_stage_i.pt
$T train --data $WR/train_r.yaml --out $WR/signs_r.pt --init $WR/init_stage_i.pt --epochs 4 --imgsz 640,480 \
  --crop 256,192 --batch 8 --lr 1.5e-3 --seed 0 --repeat-threshold 0.4 --threads 1 \
  --min-side road_sign=12,shop_sign=12 --min-side-after-augment --min-visible 0 --no-calibrate
$S scenario --out $WR/sim/val_street_4 --seed 4 --duration-s 30 --altitude-m 50 --preset street --ground-fps 5 \
  --uav-fps 2.5 --no-survey -q
{ echo "path: $WR"; echo "val:"; for d in real/gtsdb_val real/signboards_val_street sim/val4_street sim/val4_dark; do
  echo "  - $d/images"; done; echo "$N"; } > $WR/cal.yaml
printf "path: $WR/sim/val_street_4/labels\nval: images\n$N\n" > $WR/cal_uav.yaml
$T calibrate --model $WR/signs_r.pt --data $WR/cal.yaml --min-side road_sign=10,shop_sign=11 --tile
$T calibrate --model $WR/signs_r.pt --data $WR/cal_uav.yaml --classes ground_vehicle
$T export --model $WR/signs_r.pt --out $WR/signs_r.onnx
# 11c. measure (models/README.md "Real photos"): real and simulator sets side by side, capacity against speed.
#      Stage R is NOT shipped (it falls under the simulator held-out floors): shared/detector/models/ stays stage I.
.venv/bin/python -m sitl.simviews --out $WR/sim/h9_street --seed 9 --preset street
printf "path: $WR/sim/h9_street\ntest: images\n$N\n" > $WR/h9_street.yaml
printf "path: $WR/sim\ntest:\n  - val4_street/images\n  - val4_dark/images\n$N\n" > $WR/sim_val4.yaml
for m in $WR/signs_r.onnx shared/detector/models/signs.onnx; do
  $T eval --model $m --tile --data $WR/real/gtsdb_val.yaml --data $WR/real/signboards_val_street.yaml \
    --data $WR/real/signboards_val.yaml --data $WR/sim_val4.yaml --data $WR/h9_street.yaml
  $T eval --model $m --data $WR/real/gtsdb_val.yaml
done
.venv/bin/python -m benchmarks.detector_capacity --threads 2 --real-dir $WR/real --eval S=$WR/signs_r.onnx
# 11d. stage R2 (tried, not shipped): R with the simulator data three times over in the sample order, epoch 1 of a
#      2-epoch schedule at lr 5e-4 (stopped there for the session's time), calibrated and measured as R
{ sed -n '1,/^val:/p' $WR/train_r.yaml | sed '$d'; for r in 1 2; do grep "  - sim/" $WR/train_r.yaml | grep -v val4; done
  sed -n '/^val:/,$p' $WR/train_r.yaml; } > $WR/train_r2.yaml
$T train --data $WR/train_r2.yaml --out $WR/signs_r2.pt --init $WR/signs_r.pt --epochs 2 --stop-after 1 \
  --imgsz 640,480 --crop 256,192 --batch 8 --lr 5e-4 --seed 2 --repeat-threshold 0.4 --threads 1 \
  --min-side road_sign=12,shop_sign=12 --min-side-after-augment --min-visible 0 --no-calibrate
$T calibrate --model $WR/signs_r2.pt --data $WR/cal.yaml --min-side road_sign=10,shop_sign=11 --tile
$T calibrate --model $WR/signs_r2.pt --data $WR/cal_uav.yaml --classes ground_vehicle
$T export --model $WR/signs_r2.pt --out $WR/signs_r2.onnx
$T eval --model $WR/signs_r2.onnx --tile --data $WR/real/gtsdb_val.yaml --data $WR/real/signboards_val_street.yaml \
  --data $WR/real/signboards_val.yaml --data $WR/sim_val4.yaml --data $WR/h9_street.yaml
