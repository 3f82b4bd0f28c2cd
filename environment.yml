# Conda users: `conda env create -f environment.yml && conda activate smdnets`.
# GPU users add `pytorch-cuda` from the pytorch channel or install the CUDA wheel of torch.
name: smdnets
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pytorch>=2.2
  - numpy
  - pandas
  - matplotlib
  - opencv
  - tqdm
  - pip:
      - -e ".[book,test,dev]"
