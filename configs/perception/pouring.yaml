# SOLVEPERCEPTION on the 12 pouring sequences (paper §5.4, appendix E), reduced to run in minutes on 2 CPU cores:
#   python train.py perceive --config configs/perception/pouring.yaml
# The code defaults (spnets_gym.perception.train.PerceptionConfig) are the paper's settings; see paper.yaml.
# Only values that differ from the code are written here; unknown keys are errors.
sequences:
  frames: 60              # 2 s per sequence at 30 Hz (paper preset: 90, 3 s)
training:
  pretrain_iterations: 1000  # paper: 48,000
  e2e_iterations: 40        # paper: 3,500
  window: 10                # frames unrolled per end-to-end step (paper: 30)
  learning_rate: 0.001      # paper: 1e-4; ten times larger for the 48x shorter schedule
run:
  name: perception_pouring
  threads: 1
