"""The house: artifact layout, params, the runner, file formats, renders and previews."""
