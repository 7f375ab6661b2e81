# SOLVEPERCEPTION with the paper's training schedule (appendix E.1): 48,000 pre-training iterations (batch 4)
# and 3,500 end-to-end iterations unrolled over 30 frames, Adam at lr 1e-4 — the code defaults of
# spnets_gym.perception.train.PerceptionConfig, so this preset only names the run. Days on 2 CPU cores:
#   python train.py perceive --config configs/perception/paper.yaml
run:
  name: perception_paper
