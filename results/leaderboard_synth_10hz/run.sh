#!/bin/sh
# The runs of this leaderboard (README.md), from the repository root, as they were run on
# 2026-12-20: two queues side by side, one torch thread each, on the 2-core development machine.
# Every run: the default synthetic set, the default 5-epoch CPU recipe, the val split scored after
# every epoch (the learning curve). Run names get the overrides as a suffix.
set -e
R=results/leaderboard_synth_10hz
COMMON="eval.every=1 threads=1 train.progress=false results_dir=$R"
# queue A
python -m bench.train -m model=pointpillars_cpu,pillarbin_cpu,centerpoint_cpu seed=0 $COMMON &
# queue B
python -m bench.train -m model=second_lite_cpu,voxelnet_cpu seed=0 $COMMON &
wait
# Pillar-Bin with its z output starting at the Car anchors' centre (the default since this run)
python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 seed=0 $COMMON &
# SeSame-pillar on ground-truth painted points (stopped at epoch 2 and resumed with resume=true
# after rotated_nms was made blockwise; the result does not depend on it: NMS is exact either way)
python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_gt seed=0 $COMMON &
wait
# second seeds, as far as the session allowed
python -m bench.train model=pointpillars_cpu seed=1 $COMMON
python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 seed=1 $COMMON
python -m bench.train model=second_lite_cpu seed=1 $COMMON
# 2026-12-21 (after the memory-sampler fix, 06351bf): two queues side by side again.
# queue A: PV-RCNN++ (3 epochs: 5 did not fit the session at 6-10 s a step); then, beside the
# next runs, its AP when only K RoIs are refined; a third Pillar-Bin seed; SeSame-voxel on
# ground-truth semantics
PV="$R/runs/pv_rcnn_pp_cpu_synth_hdl64_10hz_s0__eval.every=1,train.epochs=3,train.progress=false"
(python -m bench.train model=pv_rcnn_pp_cpu seed=0 train.epochs=3 $COMMON
 (for K in 10 20 100; do python -m bench.eval "checkpoint='$PV/checkpoints/epoch_003.pt'" num_rois=$K threads=1; done) &
 python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 seed=2 $COMMON
 python -m bench.train model=sesame_voxel_cpu dataset=synth_painted_gt seed=0 $COMMON
 wait) &
# queue B: the segmentation network, SeSame-pillar on its predicted painting (the checkpoint is
# copied to a short path: the run name carries it), a third PointPillars seed, PointPillars at
# OpenPCDet's 0.16 m pillars for one epoch (about the 0.32 m model's 5-epoch training time),
# Pillar-Bin trained with its backbone in bf16
(python -m bench.train model=seg_pillar_cpu dataset=synth_painted_gt seed=0 eval.every=null threads=1 \
    train.progress=false results_dir=$R/segmentation
 cp "$R/segmentation/runs/seg_pillar_cpu_synth_hdl64_10hz_painted_gt_s0__eval.every=null,train.progress=false/checkpoints/epoch_005.pt" \
    data/seg_pillar_cpu_s0.pt
 python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt \
    seed=0 $COMMON
 python -m bench.train model=pointpillars_cpu seed=2 $COMMON
 python -m bench.train model=pointpillars_cpu "model.voxel_size=[0.16,0.16,4.0]" "model.max_voxels=[16000,40000]" \
    train.epochs=1 seed=0 $COMMON
 python -m bench.train model=pillarbin_cpu model.head.z_init=-1.0 "train.speed.bf16_stages=[backbone]" seed=0 $COMMON) &
wait
# the segmentation's share of SeSame's latency (profile/ of this folder; it ran beside queue A)
python -m bench.profile model=sesame_pillar_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt threads=1 results_dir=$R
python -m bench.profile model=sesame_pillar_cpu runtime=torch threads=1 results_dir=$R
python -m bench.profile model=pointpillars_cpu runtime=torch threads=1 results_dir=$R
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15]"
# 2026-12-21 afternoon, after 0c774c0 (PFN on real points, windowed anchor targets): longer budgets
# (issue 12, item 4). 20 epochs (3,000 steps), the one-cycle schedule over all 20, the val split
# scored every 2nd epoch, stopping early only at a plateau (train.patience=3 evaluations); two
# queues side by side, one thread a run.
LONG="eval.every=2 train.until_plateau=true train.max_epochs=20 threads=1 train.progress=false results_dir=$R"
python -m bench.train model=pointpillars_cpu seed=0 $LONG &
python -m bench.train model=pillarbin_cpu seed=0 $LONG &
# beside them (started 8 minutes later), a third queue: PointPillars trained with its backbone in
# bf16 (issue 12, item 1: its AP against the fp32 seeds)
python -m bench.train model=pointpillars_cpu "train.speed.bf16_stages=[backbone]" seed=0 $COMMON &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-21 evening: a second PointPillars seed of the 20-epoch recipe above and SECOND-lite (the
# best 3D row at 5 epochs) for 10 epochs, side by side, one thread each. (The SECOND-lite run was
# started while the default was briefly 8 epochs, so its config holds train.epochs=8, which
# train.max_epochs overrides; a rerun today gives epochs=5 there and another config key.)
# (SECOND-lite's 20-epoch run took 7.5 min an epoch beside the other and a test suite: it was
# stopped after 2 epochs, resumable with resume=true, and replaced by a 10-epoch run, 17:31 UTC.)
python -m bench.train model=pointpillars_cpu seed=1 $LONG &
python -m bench.train model=second_lite_cpu seed=0 eval.every=2 train.until_plateau=true train.max_epochs=10 \
    threads=1 train.progress=false results_dir=$R &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-21 night: the 20-epoch SECOND-lite resumed from its epoch-2 checkpoint (its config holds
# train.epochs=5, the default when it started; train.max_epochs=20 sets the schedule), beside
# pillarbin_ablation.sh (Pillar-Bin's Table-5 choices one at a time, 5 epochs, seed 0).
python -m bench.train model=second_lite_cpu seed=0 eval.every=2 train.until_plateau=true train.max_epochs=20 \
    threads=1 train.progress=false results_dir=$R resume=true &
sh $R/pillarbin_ablation.sh &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-21 night (after 47b1743: the simulator writes each cloud top beam first, as KITTI's
# files; data/synth_hdl64_10hz_n800_s0 regenerated): the committed runs re-scored in that order
# (beam_order/README.md), then a third 20-epoch PointPillars seed and a second 20-epoch SECOND-lite
# seed on the regenerated root, side by side, one thread each (resume=true continues them).
sh $R/beam_order/run.sh
python -m bench.train model=pointpillars_cpu seed=2 $LONG resume=true &
python -m bench.train model=second_lite_cpu seed=1 $LONG resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-22 (from 01:41 UTC, at b73659b): the third 20-epoch SECOND-lite seed on the regenerated
# root, one thread, alone but for the main-job runs (paused while they were timed). Commands that
# name no train= preset ran train=cpu, the default until 66f8839: to rerun them after that
# commit add train=cpu (the same config key; the run folder's name then carries train=cpu).
python -m bench.train model=second_lite_cpu seed=2 $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-23 (from 22:51 UTC, at 1be77b5): PointPillars seeds 0 and 1 of the 20-epoch recipe on
# the top-first root, side by side, one thread each (paused for a few minutes at a time while the
# training-speed benchmark ran). train=cpu is added (the default preset changed in 66f8839): the
# same config key as seed 2's run above, a folder name of its own.
python -m bench.train model=pointpillars_cpu seed=0 train=cpu $LONG resume=true &
python -m bench.train model=pointpillars_cpu seed=1 train=cpu $LONG resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 (00:04 UTC, at 07dbbec): SECOND-lite seed 0 of the 20-epoch recipe on the top-first
# root, run as the last line of results/pillarbin_ablation_top_first/run.sh's second queue:
python -m bench.train model=second_lite_cpu seed=0 train=cpu $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 (00:58 UTC, at 9d5e7cc): Pillar-Bin seed 0 of the 20-epoch recipe on the top-first
# root, one thread, beside a test suite.
python -m bench.train model=pillarbin_cpu seed=0 train=cpu $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 (from 01:42 UTC, at 5da2620): one thread a run (paused 01:46-01:50, 01:52-02:05 and
# for a minute at a time until 02:36 while benchmarks and the DDP main-job runs had the machine):
# Pillar-Bin seeds 1 and 2 of the 20-epoch recipe on the top-first root side by side, then
# CenterPoint seeds 0 and 1 side by side (from 02:25) with seed 2 started beside them at 02:42
# (three runs on two cores until 03:33). VoxelNet's 20-epoch seeds did not fit the session.
python -m bench.train model=pillarbin_cpu seed=1 train=cpu $LONG resume=true &
python -m bench.train model=pillarbin_cpu seed=2 train=cpu $LONG resume=true &
wait
python -m bench.train model=centerpoint_cpu seed=0 train=cpu $LONG resume=true &
python -m bench.train model=centerpoint_cpu seed=1 train=cpu $LONG resume=true &
python -m bench.train model=centerpoint_cpu seed=2 train=cpu $LONG resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 (from 04:24 UTC, at 8e889c6): VoxelNet seeds 0 and 1 of the 20-epoch recipe on the
# top-first root side by side, one thread each (beside the gloo flake loops and, from 05:01, two
# Pillar-Bin runs of ../pillarbin_z_weight/run.sh); seed 2 from 06:15 (at a0fafc8; it did not
# finish in the session: resume=true continues it).
python -m bench.train model=voxelnet_cpu seed=0 train=cpu $LONG resume=true &
python -m bench.train model=voxelnet_cpu seed=1 train=cpu $LONG resume=true &
wait
python -m bench.train model=voxelnet_cpu seed=2 train=cpu $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 (from 07:08 UTC, at e700a73's plateau rule: only evaluations after the one-cycle
# warm-up are judged): VoxelNet seed 2, which the old rule had stopped after epoch 8, resumed from
# its epoch-8 checkpoint (the epoch-8 evaluation redone, the same 0.85) and trained to its cap;
# SeSame-voxel and SeSame-pillar (ground-truth semantics), seed 0, of the 20-epoch recipe beside
# it, one thread each (the pose study's Pillar-Bin trainings beside them 07:10-07:19); then
# Pillar-Bin seed 0 with a 40-epoch cap, to see how far the 20-epoch rows still were.
python -m bench.train model=voxelnet_cpu seed=2 train=cpu $LONG resume=true
python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_gt seed=0 train=cpu $LONG resume=true &
python -m bench.train model=sesame_voxel_cpu dataset=synth_painted_gt seed=0 train=cpu $LONG resume=true &
wait
python -m bench.train model=pillarbin_cpu seed=0 train=cpu eval.every=2 train.until_plateau=true train.max_epochs=40 \
    threads=1 train.progress=false results_dir=$R resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 09:25-09:54 UTC (at cfb1ec5): PV-RCNN++ seeds 0 and 1 of the 20-epoch recipe side by
# side, one thread each, about 6.7 min an epoch; stopped with SIGTERM after epoch 4 (checkpoint
# kept, status "interrupted") at the session's end: the same commands continue them.
python -m bench.train model=pv_rcnn_pp_cpu seed=0 train=cpu $LONG resume=true &
python -m bench.train model=pv_rcnn_pp_cpu seed=1 train=cpu $LONG resume=true &
wait
# 2026-12-24 10:03 UTC (at c303263): the same two continued from epoch 4, side by side (9.3 min
# an epoch: the host stepped slower than in the morning). Seed 1 was stopped with SIGTERM at 11:05
# in epoch 9 so that seed 0 might reach its cap within the session; alone seed 0 stepped hardly
# faster (7.9-8.3 min an epoch), so seed 1 was resumed beside it at 11:46. Both were stopped with
# SIGTERM before the session's end (checkpoints kept, status "interrupted"): the same commands
# continue them (resume=true); then seed 2.
python -m bench.train model=pv_rcnn_pp_cpu seed=0 train=cpu $LONG resume=true
python -m bench.train model=pv_rcnn_pp_cpu seed=1 train=cpu $LONG resume=true
python -m bench.train model=pv_rcnn_pp_cpu seed=2 train=cpu $LONG resume=true
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 13:01 UTC (at 6b24b63): seed 0 continued from epoch 19 (finished 13:15, 93.19) and
# seed 1 from epoch 15 (finished 13:57, 95.92) side by side, one thread each, 7.6-10.4 min an
# epoch; seed 2 from scratch from 13:15 on the first core, beside the Pillar-Bin ablation's runs
# (../pillarbin_ablation_20ep/run.sh) on the second; the leaderboard rebuilt after seed 1.
python -m bench.train model=pv_rcnn_pp_cpu seed=0 train=cpu $LONG resume=true && \
    python -m bench.train model=pv_rcnn_pp_cpu seed=2 train=cpu $LONG resume=true &
python -m bench.train model=pv_rcnn_pp_cpu seed=1 train=cpu $LONG resume=true
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-24 15:56 UTC (at 615c1cb): seed 2 continued from its interrupt checkpoint (epoch 12 and
# 58 batches) on one core, beside the ablation's runs on the other; the machine was shut down in
# epoch 17 (after 16:30:59) and the checkpoints with it, so what it wrote to epoch 16 is committed
# as it stood (status "running"). Finishing seed 2 means the same command on a clean folder:
python -m bench.train model=pv_rcnn_pp_cpu seed=2 train=cpu $LONG resume=true
# 2026-12-24 21:12 UTC (at 29657a6, then 1d80594): seed 2 from scratch on a clean folder (the lost
# run's files moved away), one thread, on the first core; epoch 1 ran with threads=2 (hardly faster:
# 7.6 min), then from its interrupt checkpoint with threads=1; stopped with SIGTERM at 21:44 in
# epoch 4 and resumed at 1d80594 (the same neighbours, 1.25x a step: ../benchmarks/train_speed.md).
python -m bench.train model=pv_rcnn_pp_cpu seed=2 train=cpu $LONG resume=true
# Beside it on the second core: SeSame-pillar on PREDICTED semantics at the 20-epoch recipe. The
# segmenter again at its 5-epoch recipe (the 12-21 one's checkpoint went with its machine; on
# today's code it reaches val mIoU 61.2 where the 12-21 one had 40.9, whose record is kept in
# segmentation/07b1f91_2026-12-21/), then seeds 0-2 of the detector on its painting.
python -m bench.train model=seg_pillar_cpu dataset=synth_painted_gt seed=0 eval.every=null threads=1 \
    train.progress=false results_dir=$R/segmentation resume=true
cp "$R/segmentation/runs/seg_pillar_cpu_synth_hdl64_10hz_painted_gt_s0__eval.every=null,train.progress=false/checkpoints/epoch_005.pt" \
    data/seg_pillar_cpu_s0.pt
for s in 0 1 2; do
  python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt \
      seed=$s train=cpu $LONG resume=true
done
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-25 00:11 UTC (at 7e54b2b, the same machine, its checkpoints kept): PV-RCNN++ seed 2
# continued from its interrupt checkpoint (epoch 18), finished 00:34 (96.17); on the second core
# beside it, SeSame-voxel on PREDICTED semantics (the segmenter above), seeds 0 and 1 in turn, and
# seed 2 on the first core once PV-RCNN++ had finished (00:42, at 63b08d6).
python -m bench.train model=pv_rcnn_pp_cpu seed=2 train=cpu $LONG resume=true &
pv=$!
for s in 0 1; do
  python -m bench.train model=sesame_voxel_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt \
      seed=$s train=cpu $LONG resume=true
done &
wait $pv
python -m bench.train model=sesame_voxel_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt \
    seed=2 train=cpu $LONG resume=true
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60]"
# 2026-12-25 01:50 UTC (at be3cdef, whose bench.profile prepares the segmentation network as the
# detector, BN folded and channels-last): both SeSame models on predicted painting, one thread,
# beside SeSame-voxel's seed 1 training.
python -m bench.profile model=sesame_pillar_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt threads=1 results_dir=$R
python -m bench.profile model=sesame_voxel_cpu dataset=synth_painted_pred dataset.paint.checkpoint=data/seg_pillar_cpu_s0.pt threads=1 results_dir=$R
# 2026-12-25 03:05-04:22 UTC (at 3e55221, the family-26 EPYC): how far the 20-epoch rows still were,
# with a 40-epoch cap (the annealed half after epoch 28), side by side: Pillar-Bin seed 1 (seed 0's
# 40-epoch run is above) and PointPillars seed 0. (Pillar-Bin seed 2 was queued after seed 1 and
# dropped for the road-plane runs of ../road_plane/.)
L40="eval.every=2 train.until_plateau=true train.max_epochs=40 threads=1 train.progress=false results_dir=$R"
python -m bench.train model=pillarbin_cpu seed=1 train=cpu $L40 resume=true &
python -m bench.train model=pointpillars_cpu seed=0 train=cpu $L40 resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60,120]"
# 2026-12-25 05:59-07:11 UTC (at 7a689bd, the family-26 EPYC): PointPillars seeds 1 and 2 with the
# 40-epoch cap, side by side (beside them for parts of the hour: this session's tests and scratch
# timings).
python -m bench.train model=pointpillars_cpu seed=1 train=cpu $L40 resume=true &
python -m bench.train model=pointpillars_cpu seed=2 train=cpu $L40 resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60,120]"
# 2026-12-25 from 07:39 UTC (at 706e99f, the family-26 EPYC; a first start at 07:26 was lost with
# its machine after 3 epochs, checkpoints and all, and started afresh): Pillar-Bin seed 2 and
# SeSame-pillar (ground-truth semantics) seeds 0 and 1 with the 40-epoch cap, three side by side
# on the two cores (seed 1 from 07:42). That machine was shut down again before 08:57 (the runs
# at epochs 24-26, checkpoints lost with it); from 09:04 (at 1c70f30) Pillar-Bin seed 2 and
# SeSame-pillar seed 0 were started afresh, two side by side; SeSame-pillar seed 1 was not.
python -m bench.train model=pillarbin_cpu seed=2 train=cpu $L40 resume=true &
python -m bench.train model=sesame_pillar_cpu dataset=synth_painted_gt seed=0 train=cpu $L40 resume=true &
wait
python -m bench.leaderboard results_dir=$R "budgets_cpu_min=[5,10,15,30,60,120]"
