# expect:  | file is empty
# a model file should be here
