#version 330 core
// Lit meshes, two looks. By default two lights and a rim term: enough shape cues to judge a body or
// a garment by eye (contact sheets, previews). With THREE_POINT the app's stage: a warm key from the
// front right, a cool fill from the left, a rim light from behind that separates the silhouette from
// the background, and a sky/ground ambient, tuned so grey clothing shows its folds without looking flat.
uniform vec3 u_eye;
#ifdef THREE_POINT
uniform vec3 u_key_dir;   // towards the key light, world
uniform vec3 u_fill_dir;
uniform vec3 u_rim_dir;
#endif
in vec3 v_normal;
in vec3 v_world;
in vec3 v_color;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    vec3 v = normalize(u_eye - v_world);
    if (dot(n, v) < 0.0) n = -n;  // two-sided: scans have holes, a cut-open mesh shows its inside
#ifdef THREE_POINT
    vec3 key = normalize(u_key_dir), fill = normalize(u_fill_dir), rim = normalize(u_rim_dir);
    vec3 c_key = vec3(1.00, 0.96, 0.90), c_fill = vec3(0.55, 0.62, 0.75), c_rim = vec3(0.9, 0.92, 1.0);
    float hemi = 0.5 + 0.5 * n.y;
    vec3 ambient = mix(vec3(0.07, 0.07, 0.07), vec3(0.14, 0.15, 0.17), hemi);
    vec3 light = ambient
        + c_key * max(dot(n, key), 0.0) * 0.62
        + c_fill * max(dot(n, fill), 0.0) * 0.22
        + c_rim * pow(max(dot(n, rim), 0.0), 2.0) * pow(1.0 - max(dot(n, v), 0.0), 2.0) * 0.7;
    float spec = pow(max(dot(reflect(-key, n), v), 0.0), 32.0) * 0.12;
    vec3 c = v_color * light + vec3(spec);
#else
    vec3 key = normalize(vec3(0.4, 0.8, 0.6));
    vec3 fill = normalize(vec3(-0.6, 0.2, 0.3));
    float diff = max(dot(n, key), 0.0) * 0.75 + max(dot(n, fill), 0.0) * 0.25;
    float spec = pow(max(dot(reflect(-key, n), v), 0.0), 24.0) * 0.15;
    float rim = pow(1.0 - max(dot(n, v), 0.0), 3.0) * 0.15;
    vec3 c = v_color * (0.22 + diff) + vec3(spec + rim);
#endif
    f_color = vec4(pow(c, vec3(1.0 / 2.2)), 1.0);
}
