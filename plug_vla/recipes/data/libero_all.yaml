# libero_all: the four LIBERO suites' _no_noops LeRobot datasets, equal weights
# seeds/000 "Prepare data for fine-tuning": StarVLA's LeRobot-format LIBERO data, laid out as
# playground/Datasets/LEROBOT_LIBERO_DATA/<name>/ (PLUG_VLA_DATA relocates playground/Datasets).
# Sampling weights are StarVLA's DATASET_NAMED_MIXTURES["libero_all"] (examples/LIBERO/train_files/
# data_registry/data_config.py): 1.0 each, drawn by weight regardless of dataset size
# (balance_dataset_weights false), which is what DatasetSpec.weight means here.
datasets:
  - repo_id: IPEC-COMMUNITY/libero_spatial_no_noops_1.0.0_lerobot
    root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/LEROBOT_LIBERO_DATA/libero_spatial_no_noops_1.0.0_lerobot
    weight: 1.0
    fetch: >-
      hf download IPEC-COMMUNITY/libero_spatial_no_noops_1.0.0_lerobot --repo-type dataset --local-dir {path}
      (StarVLA's examples/LIBERO/data_preparation.sh), then convert it to LeRobot v3.0 in place
      (docs/data.md: python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id IPEC-COMMUNITY/libero_spatial_no_noops_1.0.0_lerobot --root {path} --push-to-hub false)
  - repo_id: IPEC-COMMUNITY/libero_object_no_noops_1.0.0_lerobot
    root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/LEROBOT_LIBERO_DATA/libero_object_no_noops_1.0.0_lerobot
    weight: 1.0
    fetch: >-
      hf download IPEC-COMMUNITY/libero_object_no_noops_1.0.0_lerobot --repo-type dataset --local-dir {path}
      (StarVLA's examples/LIBERO/data_preparation.sh), then convert it to LeRobot v3.0 in place
      (docs/data.md: python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id IPEC-COMMUNITY/libero_object_no_noops_1.0.0_lerobot --root {path} --push-to-hub false)
  - repo_id: IPEC-COMMUNITY/libero_goal_no_noops_1.0.0_lerobot
    root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/LEROBOT_LIBERO_DATA/libero_goal_no_noops_1.0.0_lerobot
    weight: 1.0
    fetch: >-
      hf download IPEC-COMMUNITY/libero_goal_no_noops_1.0.0_lerobot --repo-type dataset --local-dir {path}
      (StarVLA's examples/LIBERO/data_preparation.sh), then convert it to LeRobot v3.0 in place
      (docs/data.md: python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id IPEC-COMMUNITY/libero_goal_no_noops_1.0.0_lerobot --root {path} --push-to-hub false)
  - repo_id: IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot
    root: ${oc.env:PLUG_VLA_DATA,playground/Datasets}/LEROBOT_LIBERO_DATA/libero_10_no_noops_1.0.0_lerobot
    weight: 1.0
    fetch: >-
      hf download IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot --repo-type dataset --local-dir {path}
      (StarVLA's examples/LIBERO/data_preparation.sh), then convert it to LeRobot v3.0 in place
      (docs/data.md: python -m lerobot.scripts.convert_dataset_v21_to_v30 --repo-id IPEC-COMMUNITY/libero_10_no_noops_1.0.0_lerobot --root {path} --push-to-hub false)
