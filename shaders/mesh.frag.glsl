#version 330 core
// Two lights and a rim term: enough shape cues to judge a body or a garment by eye.
uniform vec3 u_eye;
in vec3 v_normal;
in vec3 v_world;
in vec3 v_color;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    vec3 v = normalize(u_eye - v_world);
    if (dot(n, v) < 0.0) n = -n;  // two-sided: scans have holes, back faces show
    vec3 key = normalize(vec3(0.4, 0.8, 0.6));
    vec3 fill = normalize(vec3(-0.6, 0.2, 0.3));
    float diff = max(dot(n, key), 0.0) * 0.75 + max(dot(n, fill), 0.0) * 0.25;
    float spec = pow(max(dot(reflect(-key, n), v), 0.0), 24.0) * 0.15;
    float rim = pow(1.0 - max(dot(n, v), 0.0), 3.0) * 0.15;
    vec3 c = v_color * (0.22 + diff) + vec3(spec + rim);
    f_color = vec4(pow(c, vec3(1.0 / 2.2)), 1.0);
}
