# expect:  | expected a mapping, got the text
just some text
