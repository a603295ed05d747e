# expect:  | expected a mapping, got a list
- name: dint
- states: [x, v]
