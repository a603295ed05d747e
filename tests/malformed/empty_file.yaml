# expect:  | file is empty
