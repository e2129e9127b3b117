# The main job's recipe (model=second_lite_cpu train=quickstart, 6 epochs, bf16 backbone +
# channels-last as its `auto` picks on the AMD EPYC) on two DDP ranks of one thread each,
# BatchNorm statistics per rank (dist.sync_bn=false, torchrun's and OpenPCDet's default), seeds 0-2,
# one after the other, from the repository root. See README.md here.
R=results/main_job/ddp_ranks
for s in 0 1 2; do
  /usr/bin/time -f '%e s wall, %M KB max RSS (torchrun)' torchrun --standalone --nproc_per_node=2 -m bench.train \
      seed=$s threads=1 dist.sync_bn=false 'train.speed.bf16_stages=[backbone]' train.progress=false results_dir=$R \
      > $R/seed$s.log 2>&1
done
