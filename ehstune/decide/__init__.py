"""The decision stage (issue 21): candidates from the stored trials, their validation on
scenarios the tuner never saw, and the choice of what to deploy."""
